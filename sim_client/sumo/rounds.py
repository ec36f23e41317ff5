"""Rounds: one SP mode played again and again on one service, the same drivers coming back.

Learning each driver's response (docs/learning.md) needs the driver met more than once; a
SUMO run meets most of its human drivers in one maneuver at most. With a population of
returning drivers (``[demand] drivers``, ``sim_client.sumo.drivers``) and one service
across rounds (each round a run of its own seed, the SP's clock moved past the last), the
SP meets them again round after round, its registry keeping what it learned. An arm is
one such sequence under one learning mode (off, learn, plan), on a service of its own.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.scenario import Scenario, ScenarioError
from sim_client.sumo.drivers import DRIVER_PREFIX, Population
from sim_client.sumo.install import Api
from sim_client.sumo.matrix_stats import interval
from sim_client.sumo.run import RUN_GAP_S, ModeRun, RunMode, co_service, run_modes
from sim_client.sumo.scenario import CoScenario
from wire.learning import DriverModelRead

LEARNING_MODES = ("off", "learn", "plan")


@dataclass
class Rounds:
    """An arm's runs, in order, and what the SP had learned of each driver at the end."""

    learning: str
    runs: list[ModeRun]
    models: list[DriverModelRead]


def play_rounds(
    co: CoScenario,
    ccc: Scenario,
    folder: Path,
    mode: RunMode,
    seeds: Sequence[int],
    learning: str,
    api: Api = Api.LIBSUMO,
    progress: Callable[[str, float], None] | None = None,
) -> Rounds:
    """``mode`` once per seed on one embedded service learning as ``learning`` says; each
    round's outputs under ``folder/round-<n>/<mode>``."""
    if co.demand is None or co.demand.drivers is None:
        raise ScenarioError(f"scenario {co.meta.name}: rounds need [demand] drivers")
    if mode.controller_mode is None:
        raise ScenarioError(f"mode {mode.value} plays no SP: rounds are the SP's")
    if learning not in LEARNING_MODES:
        raise ScenarioError(f"learning {learning!r}: one of {', '.join(LEARNING_MODES)}")
    if not seeds:
        raise ScenarioError("rounds need at least one seed")
    ccc = ccc.with_values({"learning.mode": learning})
    runs: list[ModeRun] = []
    folder.mkdir(parents=True, exist_ok=True)
    with co_service(ccc, folder, None, None) as service:
        offset_s = 0.0
        for n, seed in enumerate(seeds, start=1):
            seeded = co.model_copy(update={"meta": co.meta.model_copy(update={"seed": seed})})
            runs += run_modes(
                seeded,
                ccc,
                folder / f"round-{n}",
                [mode],
                service,
                api,
                progress,
                keep_trajectories=False,
                offset_s=offset_s,
            )
            offset_s += co.sumo.duration_s + RUN_GAP_S
        models = list(service.auditor.all_driver_models())
    rounds = Rounds(learning, runs, models)
    _write_drivers(co, rounds, folder / "drivers.json")
    return rounds


def _write_drivers(co: CoScenario, rounds: Rounds, path: Path) -> None:
    """Each driver's truth beside what the SP learned of it (none: never modelled)."""
    learned = {m.vehicle_id: m for m in rounds.models}
    population = _population(co, set(learned))
    rows = [
        {
            "driver": d.id,
            "proclivity": d.proclivity,
            "stubborn": d.response_weights is not None,
            "learned": learned[d.id].model_dump(mode="json") if d.id in learned else None,
        }
        for d in population.drivers
    ]
    path.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")


def arm_figures(co: CoScenario, rounds: Rounds, skip: int = 1) -> dict[str, Any]:
    """An arm's figures over its rounds after the first ``skip`` (learning needs a start):
    the share of requested lane changes the SP completed, and the tokens the responsive
    (honest) and the stubborn human drivers forfeited, per round with their 95 % interval
    over the rounds; the stubborn flag's precision and recall against the drivers' truth."""
    measured = [r.summary for r in rounds.runs[skip:]]
    share = [s["lane_changes_completed_share"] for s in measured]
    honest = [s["tokens"].get("human", {}).get("forfeited", 0) for s in measured]
    stubborn = [s["tokens"].get("human (stubborn)", {}).get("forfeited", 0) for s in measured]
    modelled = {m.vehicle_id for m in rounds.models}
    stubborn_truth = {d.id for d in _population(co, modelled).drivers if d.response_weights}
    really = stubborn_truth & modelled
    flagged = {m.vehicle_id for m in rounds.models if m.stubborn}
    return {
        "learning": rounds.learning,
        "rounds_measured": len(measured),
        "completed_share": interval(share),
        "completed": sum(s["lane_changes_by_sp"] for s in measured),
        "requested": sum(s["lane_change_requests"] for s in measured),
        "honest_forfeited_tokens": interval(honest),
        "stubborn_forfeited_tokens": interval(stubborn),
        "drivers_modelled": len(rounds.models),
        "drivers_flagged_stubborn": len(flagged),
        "stubborn_precision": len(flagged & really) / len(flagged) if flagged else None,
        "stubborn_recall": len(flagged & really) / len(really) if really else None,
        "ledger_verified": all(r.summary["ledger_verified"] for r in rounds.runs),
        "collisions": sum(r.summary["collisions"] for r in rounds.runs),
    }


def _population(co: CoScenario, ids: set[str]) -> Population:
    """The drivers as the bridge drew them, grown to every driver id in ``ids``."""
    assert co.demand is not None
    population = Population(co.demand)
    numbers = [int(i.removeprefix(DRIVER_PREFIX)) for i in ids if i.startswith(DRIVER_PREFIX)]
    population.grow_to(max(numbers, default=-1) + 1)
    return population
