"""Runs through a service, for the commands: each run a period of its own with a unique
id, a progress bar of its ticks, one fleet of vehicles across the runs of a command."""

from __future__ import annotations

import secrets

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from planner.compliance import ControllerMode
from sim.closed_loop import max_ticks
from sim.results import RunResult
from sim.scenario import Scenario
from sim_client.console import progress_console
from sim_client.experiments import Runner
from sim_client.runner import Fleet, Service, play, play_wall


def valid_id(text: str) -> str:
    cleaned = "".join(ch if ch.isalnum() or ch in "._-" else "-" for ch in text)
    return cleaned[:64]


def service_runner(service: Service, clock: str = "stepped") -> Runner:
    """A runner playing every run through ``service``, one fleet for all of them; with
    ``clock = wall`` the SP ticks by itself and the vehicles are paced in real time."""
    fleet = Fleet()
    invocation = secrets.token_hex(3)  # keeps run ids unique across invocations

    def run(scenario: Scenario, mode: ControllerMode) -> RunResult:
        run_id = valid_id(f"{scenario.meta.name[:30]}-{invocation}-{fleet.runs + 1}-{mode.value}")
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TimeElapsedColumn(),
            console=progress_console,
            transient=True,
        ) as bar:
            task = bar.add_task(run_id, total=max_ticks(scenario))
            if clock == "wall":
                return play_wall(
                    service,
                    scenario,
                    mode,
                    run_id,
                    fleet,
                    progress=lambda k: bar.update(task, completed=k + 1),
                )
            return play(
                service,
                scenario,
                mode,
                run_id,
                fleet,
                progress=lambda k: bar.update(task, completed=k + 1),
            )

    return run
