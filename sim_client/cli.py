"""The `ccc` command line.

ccc experiment paper    --out results/paper
ccc experiment ablation --out results/ablation
ccc experiment table1   --out results/table1 [--scenario FILE] [--solver ipopt|fast]
ccc demo --out results
"""

from __future__ import annotations

import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from planner.scenario import PAPER_SCENARIO, Scenario, ScenarioError, load_scenario
from sim_client import experiments

cli = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
console = Console()
errors = Console(stderr=True)


class ExperimentName(StrEnum):
    paper = "paper"
    ablation = "ablation"
    table1 = "table1"


class SolverName(StrEnum):
    ipopt = "ipopt"
    fast = "fast"


ScenarioOption = Annotated[
    Path, typer.Option("--scenario", help="Scenario TOML file.", show_default=True)
]


@cli.callback()
def _root() -> None:
    """Social Planner for mixed traffic: cooperation compliance control of human drivers."""


def _fail(message: str) -> typer.Exit:
    errors.print(f"[red]error:[/red] {message}", highlight=False)
    return typer.Exit(code=1)


def _load(path: Path) -> Scenario:
    try:
        return load_scenario(path)
    except ScenarioError as exc:
        raise _fail(str(exc)) from None


def _progress(message: str) -> None:
    console.print(f"[dim]- {message}[/dim]", highlight=False)


@cli.command()
def experiment(
    name: Annotated[ExperimentName, typer.Argument(help="paper, ablation or table1")],
    out: Annotated[Path, typer.Option("--out", help="Folder for figures, tables and JSON.")],
    scenario: ScenarioOption = PAPER_SCENARIO,
    solver: Annotated[
        SolverName | None,
        typer.Option(help="OCP solvers: ipopt (the reference) or fast; default: the scenario's."),
    ] = None,
) -> None:
    """Run one of the paper's experiments in-process and write its results into OUT."""
    loaded = _load(scenario)
    if solver is not None:
        loaded = loaded.with_solver(solver.value)
    started = time.perf_counter()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _fail(f"cannot create {out}: {exc}") from None
    if name is ExperimentName.paper:
        _print_paper(experiments.experiment_paper(loaded, out, _progress))
    elif name is ExperimentName.ablation:
        _print_ablation(experiments.experiment_ablation(loaded, out, _progress))
    else:
        _print_table1(experiments.experiment_table1(loaded, out, progress=_progress))
    console.print(
        f"results in {out}/ ({time.perf_counter() - started:.0f} s, "
        f"solver {loaded.maneuver.solver.value})"
    )


@cli.command()
def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.", min=1, max=65535)] = 8000,
    workers: Annotated[int, typer.Option(help="Worker processes.", min=1, max=64)] = 1,
) -> None:
    """Start the Social Planner service (settings from the environment: DATABASE_URL,
    CCC_OPERATOR_TOKEN, CCC_AUDITOR_TOKEN, ...; an SQLite file by default)."""
    import uvicorn

    uvicorn.run("app.main:create_app", factory=True, host=host, port=port, workers=workers)


@cli.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Folder for all results.")] = Path("results"),
    scenario: ScenarioOption = PAPER_SCENARIO,
) -> None:
    """The paper's main run, its controller ablation and Table I, with a summary."""
    loaded = _load(scenario)
    started = time.perf_counter()
    _print_paper(experiments.experiment_paper(loaded, out / "paper", _progress))
    _print_ablation(experiments.experiment_ablation(loaded, out / "ablation", _progress))
    _print_table1(experiments.experiment_table1(loaded, out / "table1", progress=_progress))
    console.print(
        f"figures and tables in {out}/paper, {out}/ablation, {out}/table1 "
        f"({time.perf_counter() - started:.0f} s)"
    )


def _cell(value: Any, digits: int = 3) -> str:
    if value is None:
        return "Inf"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _print_paper(summary: dict[str, Any]) -> None:
    table = Table(title="Main run (paper Figs. 3-4)")
    for column in ("quantity", "paper", "ours"):
        table.add_column(column)
    paper = experiments.PAPER
    table.add_row("merging pair", str(paper["merging_pair"]), str(summary["merging_pair"]))
    table.add_row("t^l (s)", "3.0", _cell(summary["t_lateral_s"], 1))
    table.add_row("C final", "0.04", _cell(summary["C_final"]))
    table.add_row("c_1 final", "0", _cell(summary["c_final"].get("1")))
    table.add_row("c_4 final", "0.12", _cell(summary["c_final"].get("4")))
    table.add_row("Mbar_4 final", "-> 1", _cell(summary["Mbar_final"].get("4")))
    solve = summary["solve_ms_median"]
    table.add_row("C's OCP (ms)", "200", _cell(solve.get("merging_cav"), 1))
    table.add_row("vehicle OCP (ms)", "30", _cell(solve.get("front"), 1))
    console.print(table)


def _print_ablation(data: dict[str, Any]) -> None:
    table = Table(title="Controller ablation (paper Fig. 5): final P_i")
    for column in ("mode", "P_1", "P_4", "feasible"):
        table.add_column(column)
    for mode, s in data.items():
        table.add_row(
            mode, _cell(s["P_final"].get("1")), _cell(s["P_final"].get("4")), str(s["feasible"])
        )
    console.print(table)


def _print_table1(rows: list[dict[str, Any]]) -> None:
    table = Table(title="Table I: ours (paper)")
    table.add_column("mode")
    table.add_column("q_4")
    table.add_column("maneuver time (s)")
    table.add_column("energy")
    paper = experiments.PAPER_TABLE1
    for row in rows:
        ref: dict[str, Any] = paper[row["mode"]]
        qs: list[float] = paper["q"]
        index = qs.index(row["q"]) if row["q"] in qs else None
        p_time = _cell(ref["maneuver_time_s"][index], 2) if index is not None else "-"
        p_energy = _cell(ref["energy"][index], 2) if index is not None else "-"
        table.add_row(
            row["mode"],
            str(row["q"]),
            f"{_cell(row['maneuver_time_s'], 2)} ({p_time})",
            f"{_cell(row['energy'], 2)} ({p_energy})",
        )
    console.print(table)


def main() -> None:
    """Entry point. Usage errors exit with 1 (as all refused input does), not click's 2."""
    try:
        cli()
    except SystemExit as exc:
        if exc.code == 2:
            raise SystemExit(1) from None
        raise
