"""The `ccc` command line.

ccc run [SCENARIO] --out DIR [--set FIELD=VALUE] [--animate] [--through-service]
ccc sweep [SCENARIO] --set compliance.e_max=0.1,0.2,0.5 --out DIR [--workers N]
ccc experiment paper|ablation|table1 --out DIR [--scenario S] [--through-service]
ccc demo --out results
ccc periods --out DIR
ccc sim run|sumo SCENARIO --out DIR   (sumo: sim_client/sumo/command.py)
ccc sim sumo-matrix --json FILE        (the traffic matrix: sim_client/sumo/matrix_command.py)
ccc view RESULTS_DIR                   (a finished run's replay on the live page)
ccc serve
ccc scenarios
ccc ledger checkpoint --out FILE | verify --against FILE | public-key   (sim_client/ledger_cli.py)

Runs are in-process unless asked to go through the service (``--through-service`` starts
an embedded one; ``--server URL`` uses a running one). The heavy modules (the planner,
matplotlib, the service) are imported by the command that needs them, so ``ccc --help``
answers at once.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from planner.compliance import ControllerMode
from sim_client import connect
from sim_client.drivers_cli import drivers_cli
from sim_client.failures import guarded
from sim_client.ledger_cli import ledger_cli
from sim_client.sumo.command import sumo_command
from sim_client.sumo.matrix_command import matrix_command
from sim_client.view import view_command

if TYPE_CHECKING:
    from sim.scenario import Scenario
    from sim_client.experiments import Runner
    from sim_client.runner import Service

cli = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]},
)
cli.add_typer(ledger_cli, name="ledger")
cli.add_typer(drivers_cli, name="drivers")


class Solver(StrEnum):
    """``planner.problems.SolverKind``'s values, stated here so that ``ccc`` starts without
    numba (a second at every command); ``tests/sim_client/test_cli.py`` keeps them equal."""

    fast = "fast"
    ipopt = "ipopt"


class Clock(StrEnum):
    stepped = "stepped"
    wall = "wall"


class LogFormat(StrEnum):
    json = "json"
    text = "text"


class ExperimentName(StrEnum):
    paper = "paper"
    ablation = "ablation"
    table1 = "table1"


SERVE_LIMITS = {"limit_concurrency": 1000, "timeout_keep_alive": 5, "ws_max_size": 65_536}
"""What one service process takes at most (uvicorn's own defaults set no concurrency bound
and accept 16 MiB WebSocket messages)."""


class Failure(Exception):
    """A refused input or an unusable service: one line on stderr, exit code 1."""


ScenarioArgument = Annotated[
    str | None,
    typer.Argument(
        metavar="[SCENARIO]",
        help="Scenario: a file, or a shipped name (paper, random); the same as --scenario.",
    ),
]
ScenarioOption = Annotated[
    str | None,
    typer.Option(
        "--scenario",
        "-s",
        help="Scenario: a TOML file, a results folder's scenario.json, or a shipped name "
        "(paper, random; see `ccc scenarios`). Default: paper.",
    ),
]
OutOption = Annotated[Path, typer.Option("--out", "-o", help="Folder for the results.")]
ViewOption = Annotated[
    bool, typer.Option(help="Watch the run on the service's /live page, on the wall clock.")
]
SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="FIELD=VALUE: change a scenario field (compliance.e_max=0.5, "
        "vehicles.4.proclivity=0.3); validated like the file. Repeatable.",
    ),
]
SeedOption = Annotated[
    int | None, typer.Option(help="Seed of the scenario's random draw (scenario random).")
]
SolverOption = Annotated[
    Solver | None, typer.Option(help="OCP solvers: fast or ipopt; default: the scenario's.")
]
ModeOption = Annotated[
    ControllerMode, typer.Option(help="Cost controllers acting (none: the baseline).")
]
ClockOption = Annotated[
    Clock,
    typer.Option(
        help="stepped: C asks for each t_k; wall: the SP ticks by itself in real time and "
        "pushes the references (through a service)."
    ),
]
OverwriteOption = Annotated[
    bool, typer.Option(help="Replace a results folder that holds other inputs.")
]
ThroughServiceOption = Annotated[
    bool,
    typer.Option(
        help="Play every vehicle through an embedded SP service (SQLite) instead "
        "of in-process; the ledger is verified after each run."
    ),
]
ServerOption = Annotated[
    str | None,
    typer.Option(help="Play through a running service at this URL (needs the tokens)."),
]
OperatorOption = Annotated[
    str | None, typer.Option(envvar="CCC_OPERATOR_TOKEN", help="With --server: operator token.")
]
AuditorOption = Annotated[
    str | None, typer.Option(envvar="CCC_AUDITOR_TOKEN", help="With --server: auditor token.")
]


def _version(value: bool) -> None:
    if value:
        from sim_client.outputs import version

        typer.echo(f"ccc {version()}")
        raise typer.Exit()


@cli.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
) -> None:
    """Social Planner for mixed traffic: cooperation compliance control of human drivers
    (Li and Cassandras). Runs are in-process unless --through-service or --server."""


# -- shared steps ---------------------------------------------------------------------------


def _scenario(
    positional: str | None,
    option: str | None,
    sets: list[str] | None = None,
    seed: int | None = None,
    solver: Solver | None = None,
) -> Scenario:
    """The scenario named (by argument or --scenario), drawn (random) and changed (--set,
    --solver), validated like a file."""
    from sim.scenario import named_scenario
    from sim_client.sweep import parse_sets

    if positional and option and positional != option:
        raise Failure(f"two scenarios given: {positional} and --scenario {option}")
    name = positional or option or "paper"
    if seed is not None and seed < 0:
        raise Failure(f"--seed {seed}: a seed is a non-negative integer")
    if seed is not None and name not in ("random", "traffic"):
        raise Failure(
            f"--seed: scenario {name} draws nothing at random (the closed loop is "
            "deterministic); --seed applies to the scenarios random and traffic"
        )
    scenario = named_scenario(name, seed)
    values: dict[str, Any] = {}
    for field, given in parse_sets(sets or []).items():
        if len(given) != 1:
            raise Failure(f"--set {field}: one value here (ccc sweep takes several)")
        values[field] = given[0]
    if solver is not None:
        values["maneuver.solver"] = solver.value
    return scenario.with_values(values, f"{name} with --set") if values else scenario


def _inputs(kind: str, scenario: Scenario, **more: Any) -> dict[str, Any]:
    return {"command": kind, "scenario": scenario.model_dump(mode="json"), **more}


@contextmanager
def _results(
    out: Path, inputs: dict[str, Any], scenario: Scenario, overwrite: bool
) -> Iterator[Path]:
    """Check ``out`` first; write into a temporary folder renamed into place at the end."""
    from sim_client.outputs import atomic_folder, check_out, write_provenance

    check_out(out, inputs, overwrite)
    with atomic_folder(out) as folder:
        write_provenance(folder, inputs, scenario)
        yield folder


def _runner(service: Service | None, clock: str = "stepped") -> Runner:
    from sim_client import experiments

    if service is None:
        return experiments.in_process
    from sim_client.service_runs import service_runner

    return service_runner(service, clock)


# -- commands -------------------------------------------------------------------------------


@cli.command()
def run(
    out: OutOption,
    scenario_name: ScenarioArgument = None,
    scenario: ScenarioOption = None,
    set_: SetOption = None,
    seed: SeedOption = None,
    mode: ModeOption = ControllerMode.BOTH,
    solver: SolverOption = None,
    animate: Annotated[bool, typer.Option(help="Also write the maneuver as maneuver.gif.")] = False,
    through_service: ThroughServiceOption = False,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
    overwrite: OverwriteOption = False,
    clock: ClockOption = Clock.stepped,
    view: ViewOption = False,
) -> None:
    """One closed-loop run of a scenario: summary.json, series, CSVs, figures (and a GIF)."""
    with guarded(Failure):
        loaded = _scenario(scenario_name, scenario, set_, seed, solver)
        clock = Clock.wall if view else clock  # watched as it is played, in real time
        through_service = through_service or clock is Clock.wall
        runner = "service" if through_service or server else "in-process"
        inputs = _inputs(
            "run", loaded, mode=mode.value, seed=seed, runner=runner, clock=clock.value
        )
        started = time.perf_counter()
        from sim_client import console, experiments

        with _results(out, inputs, loaded, overwrite) as folder:
            with connect.service_for(
                through_service, server, operator_token, auditor_token, view
            ) as service:
                result = _runner(service, clock.value)(loaded, mode)
            summary = experiments.write_run(result, folder)
            if animate:
                from sim_client.animation import animate as write_gif

                write_gif(result, folder / "maneuver.gif")
        console.print_run(loaded, summary)
        verified = summary.get("ledger_verified")
        ledger = "" if verified is None else f"; ledger verified: {verified}"
        console.say(f"results in {out}/ ({time.perf_counter() - started:.1f} s{ledger})")


@cli.command()
def sweep(
    out: OutOption,
    scenario_name: ScenarioArgument = None,
    set_: SetOption = None,
    scenario: ScenarioOption = None,
    metric: Annotated[
        list[str] | None,
        typer.Option(help="A summary key to tabulate (C_final, c_final.4, ...). Repeatable."),
    ] = None,
    seed: SeedOption = None,
    mode: ModeOption = ControllerMode.BOTH,
    solver: SolverOption = None,
    workers: Annotated[
        int | None, typer.Option(min=1, max=64, help="Processes; default: the cores.")
    ] = None,
    overwrite: OverwriteOption = False,
) -> None:
    """A grid over scenario fields (--set FIELD=V1,V2,... per axis), in parallel processes:
    sweep.csv, sweep.md, sweep.json and sweep.png of the chosen metrics."""
    with guarded(Failure):
        from sim_client import console
        from sim_client import sweep as grid_sweep

        if not set_:
            raise Failure("--set FIELD=V1,V2,... is needed: the axes of the grid")
        base = _scenario(scenario_name, scenario, None, seed, solver)
        axes = grid_sweep.parse_sets(set_)
        points = grid_sweep.grid(axes)
        scenarios = grid_sweep.scenarios(base, points)
        metrics = list(metric or grid_sweep.default_metrics(base))
        inputs = _inputs("sweep", base, axes=axes, metrics=metrics, mode=mode.value, seed=seed)
        count = workers or grid_sweep.default_workers()
        started = time.perf_counter()
        with _results(out, inputs, base, overwrite) as folder:
            console.progress(f"{len(points)} points on {min(count, len(points))} processes")
            summaries = grid_sweep.run_grid(
                scenarios,
                mode,
                count,
                lambda done, total: console.progress(f"{done}/{total} points"),
            )
            rows = grid_sweep.rows_of(points, summaries, metrics)
            grid_sweep.write_sweep(folder, axes, rows, summaries, metrics)
        console.print_sweep([*axes, *metrics], rows)
        console.say(f"results in {out}/ ({time.perf_counter() - started:.1f} s)")


@cli.command()
def experiment(
    name: Annotated[ExperimentName, typer.Argument(help="paper, ablation or table1")],
    out: OutOption,
    scenario: ScenarioOption = None,
    set_: SetOption = None,
    solver: SolverOption = None,
    vehicle: Annotated[
        str | None,
        typer.Option(help="table1: the human driver whose q varies; default: the one behind C."),
    ] = None,
    through_service: ThroughServiceOption = False,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
    overwrite: OverwriteOption = False,
) -> None:
    """One of the paper's experiments (Figs. 3-4, Fig. 5 or Table I) on a scenario."""
    with guarded(Failure):
        loaded = _scenario(None, scenario, set_, None, solver)
        if vehicle is not None and name is not ExperimentName.table1:
            raise Failure("--vehicle is for table1")
        runner = "service" if through_service or server else "in-process"
        inputs = _inputs(f"experiment {name.value}", loaded, vehicle=vehicle, runner=runner)
        started = time.perf_counter()
        with _results(out, inputs, loaded, overwrite) as folder:
            with connect.service_for(
                through_service, server, operator_token, auditor_token
            ) as service:
                _run_experiment(name, loaded, folder, _runner(service), vehicle)
        from sim_client.console import say

        say(f"results in {out}/ ({time.perf_counter() - started:.1f} s, {runner})")


def _run_experiment(
    name: ExperimentName, scenario: Scenario, out: Path, run: Runner, vehicle: str | None = None
) -> None:
    from sim_client import console, experiments
    from sim_client.console import progress

    if name is ExperimentName.paper:
        console.print_run(scenario, experiments.experiment_paper(scenario, out, progress, run))
    elif name is ExperimentName.ablation:
        console.print_ablation(
            scenario, experiments.experiment_ablation(scenario, out, progress, run)
        )
    else:
        rows = experiments.experiment_table1(
            scenario, out, progress=progress, run=run, vehicle_id=vehicle
        )
        console.print_table1(scenario, rows)


@cli.command()
def demo(
    out: OutOption = Path("results"),
    scenario: ScenarioOption = None,
    solver: SolverOption = None,
    overwrite: OverwriteOption = False,
) -> None:
    """The paper's three experiments in-process, then one run through an embedded service
    with its ledger verified: OUT/paper, OUT/ablation, OUT/table1, OUT/service."""
    with guarded(Failure):
        from sim_client.demo import run_demo

        loaded = _scenario(None, scenario, None, None, solver)
        started = time.perf_counter()
        for name in ExperimentName:
            inputs = _inputs(f"experiment {name.value}", loaded, vehicle=None, runner="in-process")
            with _results(out / name.value, inputs, loaded, overwrite) as folder:
                _run_experiment(name, loaded, folder, _runner(None))
        local_s = time.perf_counter() - started
        inputs = _inputs("run", loaded, mode="both", seed=None, runner="service")
        with _results(out / "service", inputs, loaded, overwrite) as folder:
            with connect.service_for(True, None, None, None) as service:
                assert service is not None
                run_demo(service, loaded, folder, out / "paper" / "summary.json")
        from sim_client.console import say

        service_s = time.perf_counter() - started - local_s
        say(
            f"figures and tables in {out}/paper, {out}/ablation, {out}/table1; one run "
            f"through the service in {out}/service ({local_s:.0f} s in-process, "
            f"{service_s:.0f} s through the service)"
        )


@cli.command()
def periods(
    out: OutOption,
    count: Annotated[int, typer.Option("--periods", min=1, max=200, help="Driving periods.")] = 6,
    seed: Annotated[int, typer.Option(help="Seed of the random traffic.")] = 1,
    scenario: ScenarioOption = None,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
    overwrite: OverwriteOption = False,
) -> None:
    """Periods one after another through the service (the ledger carries wallets and
    costs): new traffic, the same drivers."""
    with guarded(Failure):
        from sim_client import console
        from sim_client.periods import run_periods, write_periods

        loaded = _scenario(None, scenario)
        inputs = _inputs("periods", loaded, periods=count, seed=seed, runner="service")
        with _results(out, inputs, loaded, overwrite) as folder:
            with connect.service_for(True, server, operator_token, auditor_token) as service:
                assert service is not None
                rows = run_periods(service, loaded, count, seed, progress=console.progress)
            write_periods(rows, folder)
        console.print_periods(rows)
        console.say(f"results in {out}/")


@cli.command()
def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.", min=1, max=65535)] = 8000,
    workers: Annotated[
        int,
        typer.Option(
            min=1, max=64, help="Worker processes: one (scale out by replicas; docs/service.md)."
        ),
    ] = 1,
    log_format: Annotated[
        LogFormat, typer.Option(help="json: one JSON object per line; text: plain lines.")
    ] = LogFormat.json,
    limit_concurrency: Annotated[
        int, typer.Option(help="Connections and tasks at once; past it new ones get 503.")
    ] = SERVE_LIMITS["limit_concurrency"],
    timeout_keep_alive: Annotated[
        int, typer.Option(help="Seconds an idle keep-alive connection is kept.")
    ] = SERVE_LIMITS["timeout_keep_alive"],
    ws_max_size: Annotated[
        int, typer.Option(help="Largest WebSocket message in bytes.")
    ] = SERVE_LIMITS["ws_max_size"],
    replicas: Annotated[
        int, typer.Option(min=1, max=16, help="N processes on one PostgreSQL (docs/deploy.md).")
    ] = 1,
) -> None:
    """Start the Social Planner service (settings from the environment: DATABASE_URL,
    CCC_OPERATOR_TOKEN, CCC_AUDITOR_TOKEN, ...; an SQLite file by default). Put a proxy
    with per-client limits and header timeouts in front of it (docs/deploy.md)."""
    from app.logs import serve as serve_app

    serve_app(
        host,
        port,
        workers,
        log_format.value,
        limit_concurrency=limit_concurrency,
        timeout_keep_alive=timeout_keep_alive,
        ws_max_size=ws_max_size,
        replicas=replicas,
    )


@cli.command()
def scenarios() -> None:
    """The scenarios shipped with the package, by name (and random, a seeded draw)."""
    from sim.scenario import SCENARIOS, bundled_scenarios

    for name in bundled_scenarios():
        typer.echo(f"{name}\t{SCENARIOS / f'{name}.toml'}")
    typer.echo("random\ta random draw of 5 fast-lane vehicles on the paper's parameters (--seed)")


sim_cli = typer.Typer(
    help="Runs played through a Social Planner service (embedded, or --server URL).",
    no_args_is_help=True,
)
cli.add_typer(sim_cli, name="sim")


@sim_cli.command("run")
def sim_run(
    out: OutOption,
    scenario_name: ScenarioArgument = None,
    scenario: ScenarioOption = None,
    set_: SetOption = None,
    seed: SeedOption = None,
    mode: ModeOption = ControllerMode.BOTH,
    solver: SolverOption = None,
    clock: ClockOption = Clock.stepped,
    server: ServerOption = None,
    operator_token: OperatorOption = None,
    auditor_token: AuditorOption = None,
    overwrite: OverwriteOption = False,
    view: ViewOption = False,
) -> None:
    """One run through the service: stepped (C asks for each t_k) or --clock wall (the SP
    ticks by itself, the vehicles are paced in real time, report over their streams and
    act on the pushed references); --view: on the wall clock, watched on /live."""
    run(
        out,
        scenario_name,
        scenario,
        set_,
        seed,
        mode,
        solver,
        False,
        True,
        server,
        operator_token,
        auditor_token,
        overwrite,
        clock,
        view,
    )


cli.command("view")(view_command)

sim_cli.command("sumo")(sumo_command)
sim_cli.command("sumo-matrix")(matrix_command)


def main() -> None:
    """Entry point. Usage errors exit with 1 (as all refused input does), not click's 2."""
    try:
        cli()
    except SystemExit as exc:
        if exc.code == 2:
            raise SystemExit(1) from None
        raise
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        raise SystemExit(130) from None
