"""A grid over any scenario fields, run in parallel processes: one row per point, the
chosen metrics in one CSV, Markdown table, JSON and plot.

>>> axes = parse_sets(["compliance.e_max=0.1,0.2,0.5", "vehicles.4.proclivity=0,0.5"])
>>> points = grid(axes)                       # 6 points, the last axis fastest
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from planner.compliance import ControllerMode
from sim.scenario import Scenario, ScenarioError

MAX_POINTS = 10_000
DEFAULT_METRICS = ("feasible", "t_lateral_s", "maneuver_time_s", "energy", "C_final")


def parse_value(text: str) -> Any:
    """A ``--set`` value: JSON where it parses (numbers, true/false, lists), else text."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def split_values(text: str) -> list[str]:
    """``0.1,0.2`` -> two values; commas inside brackets stay (``[0.1,0.2],[0.5,0.5]``)."""
    values, depth, current = [], 0, ""
    for ch in text:
        depth += {"[": 1, "]": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            values.append(current)
            current = ""
        else:
            current += ch
    values.append(current)
    return [v.strip() for v in values]


def parse_sets(sets: Sequence[str]) -> dict[str, list[Any]]:
    """``FIELD=V1,V2,...`` options as the grid's axes, in the order given."""
    axes: dict[str, list[Any]] = {}
    for entry in sets:
        field, sep, values = entry.partition("=")
        field = field.strip()
        if not sep or not field or not values.strip():
            raise ScenarioError(f"--set {entry!r}: write FIELD=VALUE[,VALUE...]")
        if field in axes:
            raise ScenarioError(f"--set {field}: given twice")
        axes[field] = [parse_value(v) for v in split_values(values)]
        if any(v == "" for v in axes[field]):
            raise ScenarioError(f"--set {entry!r}: an empty value")
    return axes


def grid(axes: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """Every combination of the axes' values (the last axis varies fastest)."""
    size = math.prod(len(v) for v in axes.values())
    if size > MAX_POINTS:
        raise ScenarioError(f"the grid has {size} points, more than {MAX_POINTS}")
    names = list(axes)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*axes.values())]


def scenarios(base: Scenario, points: Sequence[dict[str, Any]]) -> list[Scenario]:
    """Each point's scenario, validated like a file before anything runs."""
    return [base.with_values(point, f"--set {point_label(point)}") for point in points]


def point_label(point: dict[str, Any]) -> str:
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in point.items())


def metric_value(summary: dict[str, Any], metric: str) -> Any:
    """``C_final`` or, for a summary entry by vehicle, ``c_final.4``."""
    key, _, vehicle = metric.partition(".")
    if key not in summary:
        raise ScenarioError(f"--metric {metric}: not a summary key ({', '.join(summary)})")
    value = summary[key]
    if vehicle:
        if not isinstance(value, dict) or vehicle not in value:
            raise ScenarioError(f"--metric {metric}: {key} has no entry {vehicle!r}")
        return value[vehicle]
    if isinstance(value, dict | list):
        raise ScenarioError(f"--metric {metric}: a table by vehicle; name one ({key}.<id>)")
    return value


def default_metrics(base: Scenario) -> list[str]:
    hdvs = [v.id for v in base.fast_lane if v.kind == "HDV"]
    return [*DEFAULT_METRICS, *(f"c_final.{h}" for h in hdvs), *(f"P_final.{h}" for h in hdvs)]


def run_point(scenario: Scenario, mode: ControllerMode) -> dict[str, Any]:
    """One point, in a worker process: its summary (t^l on the sampling grid, as in a
    run's summary.json)."""
    from sim.closed_loop import run_closed_loop
    from sim.results import gridded_summary

    return gridded_summary(run_closed_loop(scenario, mode))


def run_grid(
    points: Sequence[Scenario],
    mode: ControllerMode,
    workers: int,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Every point's summary, in order, on ``workers`` processes (1: this process)."""
    if workers <= 1 or len(points) <= 1:
        found = []
        for index, scenario in enumerate(points):
            found.append(run_point(scenario, mode))
            if progress:
                progress(index + 1, len(points))
        return found
    context = multiprocessing.get_context("spawn")  # no state of this process shared
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = [pool.submit(run_point, scenario, mode) for scenario in points]
        results = []
        for index, future in enumerate(futures):
            results.append(future.result())
            if progress:
                progress(index + 1, len(points))
        return results


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def rows_of(
    points: Sequence[dict[str, Any]], summaries: Sequence[dict[str, Any]], metrics: Sequence[str]
) -> list[dict[str, Any]]:
    return [
        {**point, **{m: metric_value(s, m) for m in metrics}}
        for point, s in zip(points, summaries, strict=True)
    ]


def write_sweep(
    out: Path,
    axes: dict[str, list[Any]],
    rows: Sequence[dict[str, Any]],
    summaries: Sequence[dict[str, Any]],
    metrics: Sequence[str],
) -> None:
    """sweep.json (every point's full summary), sweep.csv, sweep.md, sweep.png."""
    points = [{a: r[a] for a in axes} for r in rows]
    document = [{"point": p, "summary": s} for p, s in zip(points, summaries, strict=True)]
    (out / "sweep.json").write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    columns = [*axes, *metrics]
    with (out / "sweep.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow(["" if row[c] is None else row[c] for c in columns])
    (out / "sweep.md").write_text(markdown(columns, rows), encoding="utf-8")
    plot_sweep(out / "sweep.png", axes, rows, metrics)


def cell(row: dict[str, Any], column: str) -> str:
    value = row[column]
    if value is None:
        return "infeasible" if row.get("feasible") is False else "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    lines += ["| " + " | ".join(cell(r, c) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def plot_sweep(
    path: Path, axes: dict[str, list[Any]], rows: Sequence[dict[str, Any]], metrics: Sequence[str]
) -> None:
    """Each numeric metric against the first axis, one line per value of the others;
    infeasible points are gaps, marked with a cross on the axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first, others = next(iter(axes)), list(axes)[1:]
    numeric = [m for m in metrics if m != "feasible"]
    fig, panels = plt.subplots(
        1, max(1, len(numeric)), figsize=(4.2 * max(1, len(numeric)), 3.6), squeeze=False
    )
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(json.dumps(row[o]) for o in others), []).append(row)
    positions = {json.dumps(v): i for i, v in enumerate(axes[first])}
    for ax, metric in zip(panels[0], numeric, strict=False):
        for key, members in groups.items():
            xs = [positions[json.dumps(r[first])] for r in members]
            ys = [math.nan if r[metric] is None else float(r[metric]) for r in members]
            name = ", ".join(f"{o}={k}" for o, k in zip(others, key, strict=True)) or metric
            line = ax.plot(xs, ys, "o-", label=name)[0]
            gaps = [x for x, r in zip(xs, members, strict=True) if r.get("feasible") is False]
            ax.plot(gaps, [0.0] * len(gaps), "x", color=line.get_color(), ms=8)
        ax.set_xticks(range(len(axes[first])), [json.dumps(v) for v in axes[first]])
        ax.set(xlabel=first, ylabel=metric, title=metric)
        ax.grid(alpha=0.3)
        if others:
            ax.legend(fontsize=6)
    fig.suptitle("sweep (x on the axis: infeasible)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
