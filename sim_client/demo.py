"""``ccc demo``'s proof of the service path: the main run played once through an embedded
service, its ledger verified, and its numbers set against the in-process run's."""

from __future__ import annotations

import json
import math
from pathlib import Path

from planner.compliance import ControllerMode
from sim.scenario import Scenario
from sim_client import console, experiments
from sim_client.runner import Service
from sim_client.sdk import SPError
from sim_client.service_runs import service_runner

COMPARED = ("C_final", "t_lateral_s", "maneuver_time_s", "energy")
RELATIVE_TOLERANCE = 1e-9


def run_demo(service: Service, scenario: Scenario, out: Path, in_process_summary: Path) -> None:
    """Play the main run through ``service`` into ``out``; refuse (``SPError``) a ledger
    that does not verify or numbers that differ from the in-process run's."""
    result = service_runner(service)(scenario, ControllerMode.BOTH)
    summary = experiments.write_run(result, out)
    console.print_run(scenario, summary, "Through the service")
    if not summary["ledger_verified"]:
        raise SPError("the service's ledger did not verify after the run")
    local = json.loads(in_process_summary.read_text(encoding="utf-8"))
    differing = [key for key in COMPARED if not _same(local[key], summary[key])]
    differing += [
        f"c_final.{h}"
        for h in local["c_final"]
        if not _same(local["c_final"][h], summary["c_final"].get(h))
    ]
    if differing:
        raise SPError(f"the service run differs from the in-process run in {differing}")
    console.say(
        "service run: ledger verified; C, c_i, t^l, maneuver time and energy equal the "
        "in-process run's"
    )


def _same(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is b
    return math.isclose(a, b, rel_tol=RELATIVE_TOLERANCE, abs_tol=1e-12)
