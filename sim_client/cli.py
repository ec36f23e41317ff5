"""The `ccc` command line.

ccc experiment paper    --out results/paper
ccc experiment ablation --out results/ablation
ccc experiment table1   --out results/table1 [--scenario FILE] [--solver ipopt|fast]
ccc demo --out results
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from planner.compliance import ControllerMode
from planner.problems import SolverKind
from sim.results import RunResult
from sim.scenario import PAPER_SCENARIO, Scenario, ScenarioError, load_scenario
from sim_client import experiments
from sim_client.client import ServiceError, ServiceUnreachable, SPClient
from sim_client.embedded import embedded_server
from sim_client.periods import run_periods, write_periods
from sim_client.runner import Fleet, play

cli = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
console = Console()
errors = Console(stderr=True)


class ExperimentName(StrEnum):
    paper = "paper"
    ablation = "ablation"
    table1 = "table1"


SERVE_LIMITS = {"limit_concurrency": 1000, "timeout_keep_alive": 5, "ws_max_size": 65_536}
"""What one service process takes at most (uvicorn's own defaults set no concurrency bound
and accept 16 MiB WebSocket messages)."""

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
        SolverKind | None,
        typer.Option(help="OCP solvers: ipopt (the reference) or fast; default: the scenario's."),
    ] = None,
) -> None:
    """Run one of the paper's experiments in-process and write its results into OUT."""
    loaded = _load(scenario)
    if solver is not None:
        loaded = loaded.with_solver(solver)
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
    limit_concurrency: Annotated[
        int, typer.Option(help="Connections and tasks at once; past it new ones get 503.")
    ] = SERVE_LIMITS["limit_concurrency"],
    timeout_keep_alive: Annotated[
        int, typer.Option(help="Seconds an idle keep-alive connection is kept.")
    ] = SERVE_LIMITS["timeout_keep_alive"],
    ws_max_size: Annotated[
        int, typer.Option(help="Largest WebSocket message in bytes.")
    ] = SERVE_LIMITS["ws_max_size"],
) -> None:
    """Start the Social Planner service (settings from the environment: DATABASE_URL,
    CCC_OPERATOR_TOKEN, CCC_AUDITOR_TOKEN, ...; an SQLite file by default). Put a proxy
    with per-client limits and header timeouts in front of it (docs/deploy.md)."""
    import uvicorn

    uvicorn.run(
        "app.main:create_app",
        factory=True,
        host=host,
        port=port,
        workers=workers,
        limit_concurrency=limit_concurrency,
        timeout_keep_alive=timeout_keep_alive,
        ws_max_size=ws_max_size,
        http="app.serving:HeadTimeoutProtocol",  # a deadline on request heads
    )


sim = typer.Typer(no_args_is_help=True, help="Play scenarios against an SP service.")
cli.add_typer(sim, name="sim")

ServerOption = Annotated[
    str | None,
    typer.Option("--server", help="URL of a running service; default: start one of its own."),
]
OperatorOption = Annotated[
    str | None, typer.Option(envvar="CCC_OPERATOR_TOKEN", help="With --server: operator token.")
]
AuditorOption = Annotated[
    str | None, typer.Option(envvar="CCC_AUDITOR_TOKEN", help="With --server: auditor token.")
]


@contextmanager
def _service(
    server: str | None, operator_token: str | None, auditor_token: str | None
) -> Iterator[SPClient]:
    """A client of the given service, or of an embedded one started for this command."""
    try:
        if server is None:
            console.print("[dim]- starting an embedded service (SQLite)[/dim]")
            with embedded_server() as embedded:
                with SPClient(
                    embedded.url, embedded.operator_token, embedded.auditor_token
                ) as client:
                    yield client
            return
        if not operator_token or not auditor_token:
            raise _fail(
                "--server needs the operator and auditor tokens "
                "(--operator-token/--auditor-token or CCC_OPERATOR_TOKEN/"
                "CCC_AUDITOR_TOKEN)"
            )
        with SPClient(server, operator_token, auditor_token) as client:
            client.http.get("/readyz").raise_for_status()
            yield client
    except (ServiceUnreachable, httpx.TransportError) as exc:
        raise _fail(f"the service is unreachable: {exc}") from None
    except ServiceError as exc:
        if exc.status in (401, 403):
            raise _fail(f"the service refused a credential: {exc}") from None
        raise _fail(f"the service refused a request: {exc}") from None
    except httpx.HTTPStatusError as exc:
        raise _fail(f"the service is not ready: {exc}") from None
    except RuntimeError as exc:
        raise _fail(str(exc)) from None


def _service_runner(client: SPClient) -> experiments.Runner:
    fleet = Fleet()
    invocation = secrets.token_hex(3)  # keeps run ids unique across invocations

    def run(scenario: Scenario, mode: ControllerMode) -> RunResult:
        run_id = f"{scenario.meta.name[:30]}-{invocation}-{fleet.runs + 1}-{mode.value}"
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        ) as bar:
            ticks = (
                int(scenario.maneuver.maneuver_time_max_s / scenario.maneuver.sampling_period_s)
                + 30
            )
            task = bar.add_task(f"{run_id}", total=ticks)
            return play(
                client,
                scenario,
                mode,
                _valid_id(run_id),
                fleet,
                progress=lambda k: bar.update(task, completed=k + 1),
            )

    return run


def _valid_id(text: str) -> str:
    cleaned = "".join(ch if ch.isalnum() or ch in "._-" else "-" for ch in text)
    return cleaned[:64]


@sim.command("run")
def sim_run(
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for figures and JSON.")],
    mode: Annotated[ControllerMode, typer.Option(help="Cost controllers.")] = ControllerMode.BOTH,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
) -> None:
    """Play one scenario through the service; write summary.json, series and figures."""
    loaded = _load(scenario)
    with _service(server, operator_token, auditor_token) as client:
        result = _service_runner(client)(loaded, mode)
    out.mkdir(parents=True, exist_ok=True)
    summary = experiments.write_run(result, out)
    _print_paper(summary)
    console.print(f"ledger verified: {summary['ledger_verified']}; results in {out}/")


@sim.command("experiment")
def sim_experiment(
    name: Annotated[ExperimentName, typer.Argument(help="paper, ablation or table1")],
    out: Annotated[Path, typer.Option("--out", help="Folder for figures, tables and JSON.")],
    scenario: ScenarioOption = PAPER_SCENARIO,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
) -> None:
    """One of the paper's experiments, every run through the service."""
    loaded = _load(scenario)
    with _service(server, operator_token, auditor_token) as client:
        _run_experiment(name, loaded, out, _service_runner(client))


@sim.command("periods")
def sim_periods(
    out: Annotated[Path, typer.Option("--out", help="Folder for figures, tables and JSON.")],
    periods: Annotated[int, typer.Option(min=1, max=200, help="Driving periods.")] = 6,
    seed: Annotated[int, typer.Option(help="Seed of the random traffic.")] = 1,
    scenario: ScenarioOption = PAPER_SCENARIO,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
) -> None:
    """Periods one after another: new traffic, the same drivers, wallets and costs carried."""
    loaded = _load(scenario)
    with _service(server, operator_token, auditor_token) as client:
        rows = run_periods(client, loaded, periods, seed, progress=_progress)
    write_periods(rows, out)
    table = Table(title="Periods: the driver's P_i at the start / tokens forfeited of 20")
    table.add_column("period")
    table.add_column("feasible")
    for driver in rows[0]["drivers"]:
        table.add_column(driver)
    for row in rows:
        table.add_row(
            str(row["period"]),
            str(row["feasible"]),
            *(
                f"{d['P_driver_start']:.2f} / {d.get('forfeited', '-')}"
                for d in row["drivers"].values()
            ),
        )
    console.print(table)
    console.print(f"results in {out}/")


def _run_experiment(
    name: ExperimentName, scenario: Scenario, out: Path, run: experiments.Runner
) -> None:
    if name is ExperimentName.paper:
        _print_paper(experiments.experiment_paper(scenario, out, _progress, run))
    elif name is ExperimentName.ablation:
        _print_ablation(experiments.experiment_ablation(scenario, out, _progress, run))
    else:
        _print_table1(experiments.experiment_table1(scenario, out, progress=_progress, run=run))


@cli.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Folder for all results.")] = Path("results"),
    scenario: ScenarioOption = PAPER_SCENARIO,
) -> None:
    """The paper's main run and Table I (and the ablation) through an embedded service."""
    loaded = _load(scenario)
    started = time.perf_counter()
    with _service(None, None, None) as client:
        run = _service_runner(client)
        for name in (ExperimentName.paper, ExperimentName.ablation, ExperimentName.table1):
            _run_experiment(name, loaded, out / name.value, run)
    console.print(
        f"figures and tables in {out}/paper, {out}/ablation, {out}/table1 "
        f"({time.perf_counter() - started:.0f} s, every run through the service)"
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
    table.add_row("C's OCP (ms)", "200", _cell(solve.get("merging_cav"), 3))
    table.add_row("vehicle OCP (ms)", "30", _cell(solve.get("front"), 3))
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
