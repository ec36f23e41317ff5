"""The paper's experiments on any scenario: the main run (Figs. 3-4), the controller
ablation (Fig. 5) and Table I, each writing PNG figures, a Markdown table and JSON/CSV
into a results folder. On the paper's own scenario the tables set the paper's numbers
beside ours; on any other they show ours only.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from planner.compliance import ControllerMode
from sim.results import RunResult, gridded_summary, on_grid
from sim.scenario import Scenario, ScenarioError
from sim_client.figures import plot_compliance, plot_positions, plot_probability
from sim_client.membership import write_membership
from sim_client.replay import write_run_replay

# What the paper reports (Sec. IV), for side-by-side tables on its own scenario.
PAPER: dict[str, Any] = {
    "merging_pair": [3, 4],
    "t_lateral_s": 3.0,
    "C_final": 0.04,
    "c_final": {"1": 0.0, "4": 0.12},
    "solve_ms": {"merging_cav": 200.0, "vehicle": 30.0},
}
PAPER_TABLE1: dict[str, Any] = {
    "vehicle": "4",
    "q": [0.0, 0.2, 0.5, 0.8],
    "ccc": {"maneuver_time_s": [3.7, 3.68, 3.63, 3.51], "energy": [214.47, 130.7, 88.34, 78.85]},
    "baseline": {
        "maneuver_time_s": [None, None, 3.65, 3.51],
        "energy": [None, None, 90.86, 80.08],
    },
}
TABLE1_Q = (0.0, 0.2, 0.5, 0.8)
TABLE1_MODES = (("ccc", ControllerMode.BOTH), ("baseline", ControllerMode.NONE))
ABLATION_MODES = (ControllerMode.BOTH, ControllerMode.LOCAL, ControllerMode.GLOBAL)
INFEASIBLE = "infeasible"
MISSING = "-"

Progress = Callable[[str], None]
Runner = Callable[[Scenario, ControllerMode], RunResult]
"""Runs one closed loop: in-process (run_closed_loop) or through a service (sim_client)."""


def in_process(scenario: Scenario, mode: ControllerMode) -> RunResult:
    from sim.closed_loop import run_closed_loop

    return run_closed_loop(scenario, mode)


def _quiet(_: str) -> None:
    pass


def is_paper(scenario: Scenario) -> bool:
    """The paper's own scenario: its numbers may be set beside ours."""
    return scenario.meta.name == "paper"


def humans(scenario: Scenario) -> list[str]:
    return [v.id for v in scenario.fast_lane if v.kind == "HDV"]


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def fmt(value: float | None, digits: int = 2, feasible: bool = True) -> str:
    """A number for a table: ``infeasible`` where the maneuver failed, ``-`` where the
    value does not exist (never ``Inf``)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return INFEASIBLE if not feasible else MISSING
    return f"{value:.{digits}f}"


# -- the main run ---------------------------------------------------------------------------


def experiment_paper(
    scenario: Scenario, out: Path, progress: Progress = _quiet, run: Runner = in_process
) -> dict[str, Any]:
    """Figs. 3-4: x-t, v-t, y-t of every vehicle, Mbar_i, C and c_i; summary.json, series."""
    progress("main run: closed loop with both controllers")
    return write_run(run(scenario, ControllerMode.BOTH), out)


def write_run(result: RunResult, out: Path) -> dict[str, Any]:
    """A run's summary.json, series.json, CSVs, figures and summary.md."""
    out.mkdir(parents=True, exist_ok=True)
    summary = gridded_summary(result)
    write_json(out / "summary.json", summary)
    series = gridded_series(result)
    write_json(out / "series.json", series)
    _write_series_csv(out / "compliance.csv", series["compliance"])
    _write_positions_csv(out / "positions.csv", series["positions"])
    plot_positions(result, out / "x_t.png")
    plot_compliance(result, out / "compliance.png")
    plot_probability([result], out / "probability.png")
    write_membership(result, out)  # S(t) per tick, when the service recorded it
    write_run_replay(result, out)  # live.jsonl, money.json: `ccc view` plays them
    (out / "summary.md").write_text(run_markdown(result.scenario, summary), encoding="utf-8")
    return summary


def gridded_series(result: RunResult) -> dict[str, Any]:
    """``result.series()`` with every time on the sampling grid."""
    step = result.scenario.maneuver.sampling_period_s
    series = result.series()
    for row in series["compliance"]:
        row["t_s"] = on_grid(row["t_s"], step)
    for samples in series["positions"].values():
        for sample in samples:
            sample[0] = on_grid(sample[0], step)
    return series


def run_rows(scenario: Scenario, summary: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(quantity, the paper's value or "", ours): the rows of a run's table."""
    paper = is_paper(scenario)
    ok = bool(summary["feasible"])
    pair = summary["merging_pair_ids"]
    rows = [
        ("feasible", "yes" if paper else "", "yes" if ok else "no (C could not merge within T)"),
        (
            "merging pair: ids (numbering of S(t_0))",
            "(3, 4)" if paper else "",
            MISSING if pair is None else pair_text(pair, summary["merging_pair"]),
        ),
        (
            "t^l [s]",
            fmt(PAPER["t_lateral_s"], 1) if paper else "",
            fmt(summary["t_lateral_s"], 1, ok),
        ),
        ("maneuver time t_f^l - t_0 [s]", "", fmt(summary["maneuver_time_s"], 2, ok)),
        ("triplet energy", "", fmt(summary["energy"], 2, ok)),
        ("C final", fmt(PAPER["C_final"], 3) if paper else "", fmt(summary["C_final"], 3)),
    ]
    for h in humans(scenario):
        reported = PAPER["c_final"].get(h) if paper else None
        rows.append(
            (
                f"c_{h} final",
                fmt(reported, 3) if reported is not None else "",
                fmt(summary["c_final"].get(h), 3),
            )
        )
        rows.append((f"Mbar_{h} final", "", fmt(summary["Mbar_final"].get(h), 3)))
        rows.append((f"P_{h} final", "", fmt(summary["P_final"].get(h), 3)))
    for h, tokens in summary.get("tokens", {}).items():
        rows.append(
            (
                f"tokens of {h}: forfeited / refunded",
                "",
                f"{tokens['forfeited']} / {tokens['refunded']}",
            )
        )
    solve = summary["solve_ms_median"]
    for kind, what, reported in (
        ("merging_cav", "C's OCP, eq. 13, median solve [ms]", "200"),
        ("front", "vehicle i, eq. 14, median solve [ms]", "30"),
        ("rear", "vehicle i+1, eq. 15, median solve [ms]", "30"),
        ("keep_lane", "lane keeping, median solve [ms]", ""),
        ("lateral", "lateral, eq. 21, solve [ms]", ""),
    ):
        rows.append((what, reported if paper else "", fmt(solve.get(kind), 3)))
    return rows


def pair_text(ids: list[str | None], numbering: list[int]) -> str:
    """``3, 4 (3, 4)``; a virtual vehicle (no one ahead or behind) is ``-``."""
    shown = ", ".join(MISSING if i is None else i for i in ids)
    return f"{shown} ({numbering[0]}, {numbering[1]})"


def run_markdown(scenario: Scenario, summary: dict[str, Any]) -> str:
    rows = run_rows(scenario, summary)
    if is_paper(scenario):
        lines = ["| quantity | paper | ours |", "|---|---|---|"]
        lines += [f"| {a} | {b or MISSING} | {c} |" for a, b, c in rows]
    else:
        lines = [f"| quantity | {scenario.meta.name} |", "|---|---|"]
        lines += [f"| {a} | {c} |" for a, _, c in rows]
    return "\n".join(lines) + "\n"


# -- the ablation -------------------------------------------------------------------------


def experiment_ablation(
    scenario: Scenario, out: Path, progress: Progress = _quiet, run: Runner = in_process
) -> dict[str, Any]:
    """Fig. 5: P_i of the human drivers under both, local-only and global-only control, and
    Mbar_i, C and c_i under each."""
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for mode in ABLATION_MODES:
        progress(f"ablation: {mode.value}")
        results.append(run(scenario, mode))
    data = {r.mode.value: gridded_summary(r) for r in results}
    data_series = {r.mode.value: gridded_series(r)["compliance"] for r in results}
    write_json(out / "ablation.json", data)
    write_json(out / "ablation_series.json", data_series)
    for r in results:
        _write_series_csv(out / f"ablation_{r.mode.value}.csv", data_series[r.mode.value])
    plot_probability(results, out / "ablation_probability.png")
    for r in results:
        plot_compliance(r, out / f"ablation_compliance_{r.mode.value}.png")
    (out / "ablation.md").write_text(ablation_markdown(scenario, data), encoding="utf-8")
    return data


def ablation_columns(scenario: Scenario) -> list[str]:
    hs = humans(scenario)
    return [f"P_{h} final" for h in hs] + [f"c_{h} final" for h in hs] + ["C final", "feasible"]


def ablation_cells(scenario: Scenario, s: dict[str, Any]) -> list[str]:
    hs = humans(scenario)
    return (
        [fmt(s["P_final"].get(h), 3) for h in hs]
        + [fmt(s["c_final"].get(h), 3) for h in hs]
        + [fmt(s["C_final"], 3), "yes" if s["feasible"] else "no"]
    )


def ablation_markdown(scenario: Scenario, data: dict[str, Any]) -> str:
    columns = ablation_columns(scenario)
    lines = ["| mode | " + " | ".join(columns) + " |", "|---" * (1 + len(columns)) + "|"]
    for mode, s in data.items():
        lines.append(f"| {mode} | " + " | ".join(ablation_cells(scenario, s)) + " |")
    return "\n".join(lines) + "\n"


# -- Table I ------------------------------------------------------------------------------


def vehicle_under_test(scenario: Scenario, vehicle_id: str | None = None) -> str:
    """Table I's human driver: the one given (an unknown id, or one not a human driver of
    the fast lane, is an error), else the human driver nearest behind C at t_0 (the one
    that must give way; HDV 4 in the paper), else the nearest one."""
    hs = humans(scenario)
    if vehicle_id is not None:
        if vehicle_id not in hs:
            raise ScenarioError(
                f"--vehicle {vehicle_id}: not a human driver of the fast lane of "
                f"{scenario.meta.name} (its human drivers: {', '.join(hs) or 'none'})"
            )
        return vehicle_id
    if not hs:
        raise ScenarioError(f"Table I needs a human driver; {scenario.meta.name} has none")
    c_x = scenario.merging.x_m
    behind = [scenario.vehicle(h) for h in hs if scenario.vehicle(h).x_m <= c_x]
    pool = behind or [scenario.vehicle(h) for h in hs]
    return min(pool, key=lambda v: abs(v.x_m - c_x)).id


def experiment_table1(
    scenario: Scenario,
    out: Path,
    proclivities: Sequence[float] = TABLE1_Q,
    progress: Progress = _quiet,
    run: Runner = in_process,
    vehicle_id: str | None = None,
) -> list[dict[str, Any]]:
    """Table I: maneuver time and triplet energy against one human driver's initial
    compliance q (``vehicle_id``; default: see ``vehicle_under_test``)."""
    vehicle = vehicle_under_test(scenario, vehicle_id)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for label, mode in TABLE1_MODES:
        for q in proclivities:
            progress(f"table1: {label}, q_{vehicle} = {q:g}")
            s = gridded_summary(run(scenario.with_proclivity(vehicle, q), mode))
            rows.append(
                {
                    "mode": label,
                    "vehicle": vehicle,
                    "q": q,
                    "feasible": s["feasible"],
                    "maneuver_time_s": s["maneuver_time_s"],
                    "energy": s["energy"],
                    "t_lateral_s": s["t_lateral_s"],
                    "merging_pair": s["merging_pair"],
                }
            )
    write_json(out / "table1.json", rows)
    with (out / "table1.csv").open("w", newline="", encoding="utf-8") as handle:
        fields = ["mode", "vehicle", "q", "feasible", "maneuver_time_s", "energy", "t_lateral_s"]
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (out / "table1.md").write_text(table1_markdown(scenario, rows), encoding="utf-8")
    return rows


def paper_table1_value(scenario: Scenario, label: str, key: str, q: float, vehicle: str) -> str:
    """The paper's Table I cell, on the paper's scenario and vehicle only."""
    if not is_paper(scenario) or vehicle != PAPER_TABLE1["vehicle"] or q not in PAPER_TABLE1["q"]:
        return ""
    value = PAPER_TABLE1[label][key][list(PAPER_TABLE1["q"]).index(q)]
    return fmt(value, 2, feasible=value is not None)


def table1_cell(scenario: Scenario, row: dict[str, Any], key: str) -> str:
    ours = fmt(row[key], 2, row["feasible"])
    paper = paper_table1_value(scenario, row["mode"], key, row["q"], row["vehicle"])
    return f"{ours} ({paper})" if paper else ours


def table1_markdown(scenario: Scenario, rows: Sequence[dict[str, Any]]) -> str:
    qs = sorted({r["q"] for r in rows})
    vehicle = rows[0]["vehicle"] if rows else ""
    header = "| | " + " | ".join(f"time q_{vehicle}={q:g}" for q in qs) + " | "
    header += " | ".join(f"energy q_{vehicle}={q:g}" for q in qs) + " |"
    lines = [header, "|---" * (1 + 2 * len(qs)) + "|"]
    paper = is_paper(scenario) and vehicle == PAPER_TABLE1["vehicle"]
    for label, _ in TABLE1_MODES:
        ours = {r["q"]: r for r in rows if r["mode"] == label}
        name = "Compliance control" if label == "ccc" else "Baseline (no compliance control)"
        cells = [table1_cell(scenario, ours[q], "maneuver_time_s") for q in qs]
        cells += [table1_cell(scenario, ours[q], "energy") for q in qs]
        lines.append(f"| {name}{': ours (paper)' if paper else ''} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- files --------------------------------------------------------------------------------


def _write_series_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    ids = sorted({vid for row in rows for vid in row["Mbar"]})  # S(t) may change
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
