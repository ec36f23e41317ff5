"""The paper's experiments: the main run (Figs. 3-4), the controller ablation (Fig. 5) and
Table I, each writing PNG figures, a Markdown table and JSON/CSV into a results folder.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from planner.compliance import ControllerMode  # noqa: E402
from sim.closed_loop import run_closed_loop  # noqa: E402
from sim.results import RunResult  # noqa: E402
from sim.scenario import Scenario  # noqa: E402

# What the paper reports (Sec. IV), for side-by-side tables.
PAPER: dict[str, Any] = {
    "merging_pair": [3, 4],
    "t_lateral_s": 3.0,
    "C_final": 0.04,
    "c_final": {"1": 0.0, "4": 0.12},
    "solve_ms": {"merging_cav": 200.0, "vehicle": 30.0},
}
PAPER_TABLE1: dict[str, Any] = {
    "q": [0.0, 0.2, 0.5, 0.8],
    "ccc": {"maneuver_time_s": [3.7, 3.68, 3.63, 3.51], "energy": [214.47, 130.7, 88.34, 78.85]},
    "baseline": {
        "maneuver_time_s": [None, None, 3.65, 3.51],
        "energy": [None, None, 90.86, 80.08],
    },
}
TABLE1_Q = (0.0, 0.2, 0.5, 0.8)
HUMAN_UNDER_TEST = "4"

Progress = Callable[[str], None]


Runner = Callable[[Scenario, ControllerMode], RunResult]
"""Runs one closed loop: in-process (run_closed_loop) or through a service (sim_client)."""


def _quiet(_: str) -> None:
    pass


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def _fmt(value: float | None, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "Inf"
    return f"{value:.{digits}f}"


# -- the main run ---------------------------------------------------------------------------


def experiment_paper(
    scenario: Scenario, out: Path, progress: Progress = _quiet, run: Runner = run_closed_loop
) -> dict[str, Any]:
    """Figs. 3-4: x-t of every vehicle, Mbar_i, C and c_i; summary.json, series.json/csv."""
    out.mkdir(parents=True, exist_ok=True)
    progress("paper: closed loop with both controllers")
    return write_run(run(scenario, ControllerMode.BOTH), out)


def write_run(result: RunResult, out: Path) -> dict[str, Any]:
    """A run's summary.json, series.json, CSVs, figures and summary.md."""
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    _write_json(out / "summary.json", summary)
    series = result.series()
    _write_json(out / "series.json", series)
    _write_series_csv(out / "compliance.csv", series["compliance"])
    _write_positions_csv(out / "positions.csv", series["positions"])
    plot_positions(result, out / "x_t.png")
    plot_compliance(result, out / "compliance.png")
    plot_probability([result], out / "probability.png")
    (out / "summary.md").write_text(paper_markdown(summary), encoding="utf-8")
    return summary


def paper_markdown(summary: dict[str, Any]) -> str:
    c = summary["c_final"]
    solve = summary["solve_ms_median"]
    rows = [
        ("merging pair", str(PAPER["merging_pair"]), str(summary["merging_pair"])),
        ("t^l [s]", _fmt(PAPER["t_lateral_s"], 1), _fmt(summary["t_lateral_s"], 1)),
        ("C final", _fmt(PAPER["C_final"], 3), _fmt(summary["C_final"], 3)),
        ("c_1 final", "0", _fmt(c.get("1"), 3)),
        ("c_4 final", _fmt(0.12, 3), _fmt(c.get("4"), 3)),
        ("maneuver time [s]", "-", _fmt(summary["maneuver_time_s"], 2)),
        ("triplet energy", "-", _fmt(summary["energy"], 2)),
        ("C's OCP, eq. 13, median solve [ms]", "200", _fmt(solve.get("merging_cav"), 1)),
        ("vehicle i, eq. 14, median solve [ms]", "30", _fmt(solve.get("front"), 1)),
        (
            "vehicle i+1, eq. 15, median solve [ms] (most decided by the exact test)",
            "30",
            _fmt(solve.get("rear"), 2),
        ),
        ("lane keeping, median solve [ms]", "-", _fmt(solve.get("keep_lane"), 1)),
        ("lateral, eq. 21, solve [ms]", "-", _fmt(solve.get("lateral"), 1)),
    ]
    lines = ["| quantity | paper | ours |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c_} |" for a, b, c_ in rows]
    return "\n".join(lines) + "\n"


# -- the ablation -------------------------------------------------------------------------


ABLATION_MODES = (ControllerMode.BOTH, ControllerMode.LOCAL, ControllerMode.GLOBAL)


def experiment_ablation(
    scenario: Scenario, out: Path, progress: Progress = _quiet, run: Runner = run_closed_loop
) -> dict[str, Any]:
    """Fig. 5: P_i of the human drivers under both, local-only and global-only control, and
    Mbar_i, C and c_i under each."""
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for mode in ABLATION_MODES:
        progress(f"ablation: {mode.value}")
        results.append(run(scenario, mode))
    data = {r.mode.value: r.summary() for r in results}
    data_series = {r.mode.value: r.series()["compliance"] for r in results}
    _write_json(out / "ablation.json", data)
    _write_json(out / "ablation_series.json", data_series)
    for r in results:
        _write_series_csv(out / f"ablation_{r.mode.value}.csv", data_series[r.mode.value])
    plot_probability(results, out / "ablation_probability.png")
    for r in results:
        plot_compliance(r, out / f"ablation_compliance_{r.mode.value}.png")
    lines = [
        "| mode | P_1 final | P_4 final | c_4 final | C final | Mbar_4 final | feasible |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, s in data.items():
        lines.append(
            f"| {label} | {_fmt(s['P_final'].get('1'), 3)} | {_fmt(s['P_final'].get('4'), 3)} | "
            f"{_fmt(s['c_final'].get('4'), 3)} | {_fmt(s['C_final'], 3)} | "
            f"{_fmt(s['Mbar_final'].get('4'), 3)} | {s['feasible']} |"
        )
    (out / "ablation.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return data


# -- Table I ------------------------------------------------------------------------------


def experiment_table1(
    scenario: Scenario,
    out: Path,
    proclivities: Sequence[float] = TABLE1_Q,
    progress: Progress = _quiet,
    run: Runner = run_closed_loop,
) -> list[dict[str, Any]]:
    """Table I: maneuver time and triplet energy against HDV 4's initial compliance."""
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for label, mode in (("ccc", ControllerMode.BOTH), ("baseline", ControllerMode.NONE)):
        for q in proclivities:
            progress(f"table1: {label} q={q}")
            result = run(scenario.with_proclivity(HUMAN_UNDER_TEST, q), mode)
            s = result.summary()
            rows.append(
                {
                    "mode": label,
                    "q": q,
                    "maneuver_time_s": s["maneuver_time_s"],
                    "energy": s["energy"],
                    "t_lateral_s": s["t_lateral_s"],
                    "merging_pair": s["merging_pair"],
                }
            )
    _write_json(out / "table1.json", rows)
    with (out / "table1.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(
            handle,
            fieldnames=["mode", "q", "maneuver_time_s", "energy", "t_lateral_s"],
            extrasaction="ignore",
        )
        writer.writeheader()
        writer.writerows(rows)
    (out / "table1.md").write_text(table1_markdown(rows), encoding="utf-8")
    return rows


def table1_markdown(rows: Sequence[dict[str, Any]]) -> str:
    qs = sorted({r["q"] for r in rows})
    header = "| | " + " | ".join(f"time q={q}" for q in qs) + " | "
    header += " | ".join(f"energy q={q}" for q in qs) + " |"
    lines = [header, "|---" * (1 + 2 * len(qs)) + "|"]
    for label in ("ccc", "baseline"):
        ours = {r["q"]: r for r in rows if r["mode"] == label}
        paper = PAPER_TABLE1[label]

        def paper_value(key: str, q: float, paper: dict[str, Any] = paper) -> str:
            if q not in PAPER_TABLE1["q"]:
                return "-"
            value = paper[key][list(PAPER_TABLE1["q"]).index(q)]
            return _fmt(value)

        name = "Compliance control" if label == "ccc" else "Baseline"
        cells = [
            f"{_fmt(ours[q]['maneuver_time_s'])} ({paper_value('maneuver_time_s', q)})" for q in qs
        ]
        cells += [f"{_fmt(ours[q]['energy'])} ({paper_value('energy', q)})" for q in qs]
        lines.append(f"| {name}: ours (paper) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- files --------------------------------------------------------------------------------


def _write_series_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    ids = sorted(rows[0]["Mbar"])
    fields = ["t_s", "C"] + [f"{name}_{i}" for name in ("c", "M", "Mbar", "P", "e") for i in ids]
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(fields)
        for row in rows:
            values = [row["t_s"], row["C"]]
            for name in ("c", "M", "Mbar", "P", "e"):
                values += [row[name].get(i, "") for i in ids]
            writer.writerow(values)


def _write_positions_csv(path: Path, positions: dict[str, list[list[float]]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["vehicle", "t_s", "x_m", "y_m", "speed_mps"])
        for vid, samples in sorted(positions.items()):
            for t, x, y, v in samples:
                writer.writerow([vid, t, x, y, v])


# -- figures ------------------------------------------------------------------------------


def _label(result: RunResult, vid: str) -> str:
    numbering = result.numbering
    kind = result.scenario.vehicle(vid).kind
    if vid in numbering:
        return f"{kind} {numbering[vid]}"
    return vid


def plot_positions(result: RunResult, path: Path) -> None:
    """Fig. 3: longitudinal position (and speed) of every vehicle over the maneuver."""
    fig, (ax, ax_v) = plt.subplots(1, 2, figsize=(11, 4.2))
    times = result.trace.times_s
    for vid, states in result.trace.states.items():
        style = "--" if result.scenario.vehicle(vid).kind == "obstacle" else "-"
        label = _label(result, vid)
        ax.plot(times, [s.x_m for s in states], style, label=label)
        ax_v.plot(times, [s.speed_mps for s in states], style, label=label)
    for axis in (ax, ax_v):
        if result.t_lateral_s is not None:
            axis.axvline(result.t_lateral_s, color="grey", lw=0.8, ls=":")
        axis.set_xlabel("t [s]")
        axis.grid(alpha=0.3)
    ax.set_ylabel("x [m]")
    ax.set_title("Longitudinal positions (t^l dotted)")
    ax_v.set_ylabel("v [m/s]")
    ax_v.set_title("Speeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_compliance(result: RunResult, path: Path) -> None:
    """Fig. 4: Mbar_i of every agent, C(t), c_i(t) of the human drivers."""
    rows = result.series()["compliance"]
    t = [r["t_s"] for r in rows]
    humans = [v.id for v in result.scenario.fast_lane if v.kind == "HDV"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for vid in rows[0]["Mbar"]:
        axes[0].plot(t, [r["Mbar"][vid] for r in rows], label=_label(result, vid))
    axes[0].set_title("Compliance behaviour Mbar_i")
    axes[1].plot(t, [r["C"] for r in rows], color="k")
    axes[1].set_title("Global cost C")
    for vid in humans:
        axes[2].plot(t, [r["c"][vid] for r in rows], label=_label(result, vid))
    axes[2].set_title("Individual costs c_i")
    for ax in axes:
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_probability(results: Sequence[RunResult], path: Path) -> None:
    """Fig. 5: P_i of the human drivers, one panel per controller mode."""
    fig, axes = plt.subplots(1, len(results), figsize=(4.4 * len(results), 3.6), squeeze=False)
    for ax, result in zip(axes[0], results, strict=True):
        rows = result.series()["compliance"]
        t = [r["t_s"] for r in rows]
        for v in result.scenario.fast_lane:
            if v.kind == "HDV":
                ax.plot(t, [r["P"][v.id] for r in rows], label=_label(result, v.id))
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"P_i, controllers: {result.mode.value}")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
