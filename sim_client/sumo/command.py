"""``ccc sim sumo [SCENARIO] --out DIR`` (or ``--scenario SCENARIO``): the
co-simulation's command (registered by ``sim_client.cli``). Only typer at import: the
bridge, SUMO and matplotlib load when the command runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from sim_client.failures import guarded

MODES_HELP = (
    "Comma-separated modes: sp (the SP with compliance control), sp_fixed_p (the SP with "
    "P fixed at q), sp_traffic (the SP's traffic mode), lc2013 (SUMO alone), lc2013_tuned "
    "(SUMO alone, LC2013 tuned: the scenario's [baselines.lc2013_tuned]), sl2015 (SUMO "
    "alone, the sublane model)."
)


SCENARIO_HELP = "A co-simulation scenario: a TOML file, or paper / highway / onramp."


def sumo_command(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the results.")],
    scenario_name: Annotated[
        str | None,
        typer.Argument(metavar="[SCENARIO]", help=f"{SCENARIO_HELP} The same as --scenario."),
    ] = None,
    scenario: Annotated[
        str | None,
        typer.Option("--scenario", "-s", help=f"{SCENARIO_HELP} Default: paper."),
    ] = None,
    modes: Annotated[str, typer.Option(help=MODES_HELP)] = "sp,sp_fixed_p,lc2013",
    duration_s: Annotated[
        float | None, typer.Option("--duration", help="Simulated seconds (the file's else).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="The demand's and SUMO's seed.")] = None,
    transport: Annotated[
        str | None,
        typer.Option(
            help="The reports: streams (one per vehicle) or relay (one request a "
            "step, as a roadside unit sends them); the file's else."
        ),
    ] = None,
    api: Annotated[str, typer.Option(help="libsumo (in-process) or traci (a socket).")] = (
        "libsumo"
    ),
    server: Annotated[
        str | None, typer.Option(help="A running service (else an embedded one on SQLite).")
    ] = None,
    operator_token: Annotated[
        str | None, typer.Option(envvar="CCC_OPERATOR_TOKEN", help="With --server.")
    ] = None,
    auditor_token: Annotated[
        str | None, typer.Option(envvar="CCC_AUDITOR_TOKEN", help="With --server.")
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing results folder.")] = False,
    view: Annotated[bool, typer.Option(help="Watch the run on the service's /live page.")] = False,
) -> None:
    """SUMO runs the traffic, the bridge plays every vehicle against the SP: the modes side
    by side (table.md, summary.json), trajectories, time-space diagrams (docs/sumo.md)."""
    from sim_client import cli

    with guarded(cli.Failure):
        if scenario_name and scenario and scenario_name != scenario:
            raise cli.Failure(f"two scenarios given: {scenario_name} and --scenario {scenario}")
        chosen = scenario_name or scenario or "paper"
        _run(
            chosen,
            out,
            modes,
            duration_s,
            seed,
            api,
            server,
            operator_token,
            auditor_token,
            overwrite,
            transport,
            view,
        )


def _run(
    scenario: str,
    out: Path,
    modes: str,
    duration_s: float | None,
    seed: int | None,
    api: str,
    server: str | None,
    operator_token: str | None,
    auditor_token: str | None,
    overwrite: bool,
    transport: str | None = None,
    view: bool = False,
) -> None:
    from sim_client import cli, console
    from sim_client.sumo.install import Api, SumoUnavailable, find_sumo
    from sim_client.sumo.run import RunMode
    from sim_client.sumo.scenario import load_co_scenario

    try:
        chosen = [RunMode(m.strip()) for m in modes.split(",") if m.strip()]
        api_kind = Api(api)
    except ValueError as exc:
        raise cli.Failure(f"{exc} ({MODES_HELP} --api: libsumo or traci)") from None
    if not chosen:
        raise cli.Failure(f"no mode given: {MODES_HELP}")
    co, ccc = load_co_scenario(scenario)
    changes: dict[str, Any] = {}
    if duration_s is not None:
        changes["sumo"] = co.sumo.model_copy(update={"duration_s": duration_s})
    if seed is not None:
        changes["meta"] = co.meta.model_copy(update={"seed": seed})
    if transport is not None:
        if transport not in ("streams", "relay"):
            raise cli.Failure(f"--transport {transport!r}: streams or relay")
        changes["bridge"] = co.bridge.model_copy(update={"transport": transport})
    co = co.model_validate({**co.model_dump(), **{k: v.model_dump() for k, v in changes.items()}})
    if server is not None and not (operator_token and auditor_token):
        raise cli.Failure("--server needs --operator-token and --auditor-token")
    try:
        sumo = find_sumo(api_kind)
    except SumoUnavailable as exc:
        raise cli.Failure(str(exc)) from None
    inputs = {
        "command": "sim sumo",
        "scenario": co.model_dump(mode="json"),
        "modes": [m.value for m in chosen],
        "api": api_kind.value,
    }
    with cli._results(out, inputs, co, overwrite) as folder:  # type: ignore[arg-type]
        runs = _play(co, ccc, folder, chosen, api_kind, server, operator_token, auditor_token, view)
        from sim_client.sumo.outputs import markdown_table, write_outputs

        about = {
            "scenario": co.meta.name,
            "seed": co.meta.seed,
            "sumo": sumo.version,
            "api": api_kind.value,
            "ccc_scenario": ccc.meta.name,
        }
        write_outputs(co, runs, folder, about)
        table = markdown_table(co, runs)
    console.say(table)
    console.say(f"results in {out}/")
    _loud_failures(runs)


def _play(
    co: Any,
    ccc: Any,
    folder: Path,
    chosen: list[Any],
    api: Any,
    server: str | None,
    operator_token: str | None,
    auditor_token: str | None,
    view: bool = False,
) -> list[Any]:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from sim_client import console
    from sim_client.sumo.run import co_service, run_modes

    needs_sp = any(m.controller_mode is not None for m in chosen)
    tokens = None if server is None else (str(operator_token), str(auditor_token))
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[sim]}"),
        TimeElapsedColumn(),
        console=console.progress_console,
        transient=True,
    ) as bar:
        tasks = {
            m.value: bar.add_task(m.value, total=co.sumo.duration_s, sim="0 s") for m in chosen
        }

        def progress(mode: str, t: float) -> None:
            if round(t * 10) % 10 == 0:
                bar.update(tasks[mode], completed=t, sim=f"{t:.0f} s simulated")

        if not needs_sp:
            return run_modes(co, ccc, folder, chosen, None, api, progress)
        if server is not None:
            with co_service(ccc, folder, server, tokens, view) as service:
                return run_modes(co, ccc, folder, chosen, service, api, progress)
        # embedded: each SP mode on a service of its own, so that no mode's run starts
        # from the C(k) another mode's run left in a region (as the matrix's tasks do)
        runs = []
        for mode in chosen:
            if mode.controller_mode is None:
                runs += run_modes(co, ccc, folder, [mode], None, api, progress)
                continue
            console.progress(f"starting an embedded service (SQLite) for {mode.value}")
            with co_service(ccc, folder, None, None, view) as service:
                runs += run_modes(co, ccc, folder, [mode], service, api, progress)
        return runs


def _loud_failures(runs: list[Any]) -> None:
    """A collision with the SP, or a ledger that does not verify, fails the command."""
    from sim_client import console

    bad = []
    for r in runs:
        s = r.summary
        if r.mode.controller_mode is not None and s["collisions"]:
            bad.append(
                f"{s['collisions']} COLLISION(S) with the SP in mode {r.mode.value}: "
                f"{s['collisions_seen'][:5]}"
            )
        if s["ledger_verified"] is False:
            bad.append(f"the ledger does NOT verify after mode {r.mode.value}")
    for line in bad:
        console.error(line)
    if bad:
        raise typer.Exit(code=1)
