"""What the commands print: tables that follow the scenario (its vehicles, its human
drivers; no paper column), progress, and errors as one plain line on stderr (never parsed
as markup, so ``[v_min, v_max]`` stays)."""

from __future__ import annotations

import sys
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from sim.scenario import Scenario
from sim_client import experiments

PIPED_WIDTH = 200
"""Columns of a table written to a file or a pipe (``make demo | tee demo.log``): rich's
own 80 would cut a sweep's or the ablation's headers to ``com…``; on a terminal, its width."""


def _width(stream: Any) -> int | None:
    return None if stream.isatty() else PIPED_WIDTH


console = Console(highlight=False, width=_width(sys.stdout))
progress_console = Console(stderr=True, highlight=False)


def error(message: str) -> None:
    sys.stderr.write(f"error: {message}\n")


def progress(message: str) -> None:
    progress_console.print(f"- {message}", markup=False, style="dim")


def say(message: str) -> None:
    console.print(message, markup=False)


def _table(title: str, columns: list[str]) -> Table:
    """A table whose title, headers and cells are plain text (never markup)."""
    table = Table(title=Text(title))
    for column in columns:
        table.add_column(Text(column))
    return table


def _row(table: Table, *cells: str) -> None:
    table.add_row(*(Text(c) for c in cells))


def print_run(scenario: Scenario, summary: dict[str, Any], title: str = "Run") -> None:
    table = _table(
        f"{title}: scenario {scenario.meta.name}, controllers {summary['mode']}",
        ["quantity", "value"],
    )
    for quantity, _, ours in experiments.run_rows(scenario, summary):
        _row(table, quantity, ours)
    console.print(table)
    if not summary["feasible"]:
        say("the maneuver is infeasible: C could not merge within T")


def print_ablation(scenario: Scenario, data: dict[str, Any]) -> None:
    table = _table(
        f"Controller ablation (Fig. 5): scenario {scenario.meta.name}",
        ["controllers", *experiments.ablation_columns(scenario)],
    )
    for mode, s in data.items():
        _row(table, mode, *experiments.ablation_cells(scenario, s))
    console.print(table)


def print_table1(scenario: Scenario, rows: list[dict[str, Any]]) -> None:
    vehicle = rows[0]["vehicle"] if rows else "?"
    table = _table(
        f"Table I: scenario {scenario.meta.name}, initial compliance of {vehicle}",
        ["controllers", f"q_{vehicle}", "maneuver time [s]", "energy"],
    )
    for row in rows:
        ok = row["feasible"]
        _row(
            table,
            "compliance control" if row["mode"] == "ccc" else "baseline",
            f"{row['q']:g}",
            experiments.fmt(row["maneuver_time_s"], 2, ok),
            experiments.fmt(row["energy"], 2, ok),
        )
    console.print(table)


def print_sweep(columns: list[str], rows: list[dict[str, Any]]) -> None:
    from sim_client.sweep import cell

    table = _table(f"Sweep: {len(rows)} points", columns)
    for row in rows:
        _row(table, *(cell(row, c) for c in columns))
    console.print(table)


def print_periods(rows: list[dict[str, Any]]) -> None:
    table = _table(
        "Periods: the driver's P_i at the start / tokens forfeited of 20",
        ["period", "feasible", *rows[0]["drivers"]],
    )
    for row in rows:
        _row(
            table,
            str(row["period"]),
            "yes" if row["feasible"] else "no",
            *(
                f"{d['P_driver_start']:.2f} / {d.get('forfeited', '-')}"
                for d in row["drivers"].values()
            ),
        )
    console.print(table)
