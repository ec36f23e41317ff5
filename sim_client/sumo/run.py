"""The modes of one co-simulation, side by side on the same demand and seed:

* ``sp``          the SP with compliance control (controller_mode both);
* ``sp_fixed_p``  the SP without it (controller_mode none: P_i stays at the prior q_i,
                  the costs are published but move nobody's probability);
* ``sp_traffic``  the SP with compliance control and the planner's traffic mode, the
                  bridge playing it as ``[bridge.traffic]`` says (docs/sumo.md);
* ``lc2013``      SUMO alone: its own lane-change model (LC2013) for every vehicle, no SP;
* ``lc2013_tuned`` SUMO alone on LC2013 with the scenario's ``[baselines.lc2013_tuned]``
                  (cooperation, assertiveness, speed gain raised);
* ``sl2015``      SUMO alone on the sublane model (``[baselines.sl2015]``).

Each mode runs SUMO afresh on the same files; the SP's modes share one service, each run
with its own vehicle ids (``<mode>.<sumo id>``) and its clock moved past the previous
run's, since the service ignores reports older than what it has.
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from planner.compliance import ControllerMode
from planner.merging import PlannerMode
from sim.scenario import Scenario, ScenarioError
from sim_client.runner import Service
from sim_client.sumo.bridge import Bridge
from sim_client.sumo.emissions import energy_summary, read_trips
from sim_client.sumo.install import Api, Sumo, find_sumo
from sim_client.sumo.metrics import RunLog
from sim_client.sumo.network import demand_specs, placed_specs, sumo_command, write_files
from sim_client.sumo.scenario import CoScenario, for_traffic
from sim_client.sumo.traffic import Traffic
from wire.regions import RegionCostRead

EMBEDDED_SETTINGS = {
    # the co-simulation reports faster than real time: the per-vehicle stream limit of a
    # road (50 messages/s) would refuse a vehicle reporting at 10 Hz played 5x faster
    "CCC_WS_MESSAGES_PER_S": "2000",
    "CCC_WS_BURST": "4000",
    # the run's database is the record of a simulated run, written far faster than a road
    # writes it: its commits survive a crash of any process, not a power cut (about a
    # quarter of a traffic-mode run's wall time went to syncing every commit)
    "CCC_SQLITE_SYNCHRONOUS": "normal",
}
"""Settings of the embedded service for a co-simulation (a --server needs the same)."""
RUN_GAP_S = 5.0


class RunMode(StrEnum):
    SP = "sp"
    SP_FIXED_P = "sp_fixed_p"
    SP_TRAFFIC = "sp_traffic"
    LC2013 = "lc2013"
    LC2013_TUNED = "lc2013_tuned"
    SL2015 = "sl2015"

    @property
    def controller_mode(self) -> ControllerMode | None:
        """The SP's controller mode (None: SUMO alone, no SP)."""
        return {
            RunMode.SP: ControllerMode.BOTH,
            RunMode.SP_FIXED_P: ControllerMode.NONE,
            RunMode.SP_TRAFFIC: ControllerMode.BOTH,
        }.get(self)

    @property
    def planner_mode(self) -> PlannerMode:
        return PlannerMode.TRAFFIC if self is RunMode.SP_TRAFFIC else PlannerMode.PAPER

    def scenarios(self, co: CoScenario, ccc: Scenario) -> tuple[CoScenario, Scenario]:
        """The co-simulation and CCC scenarios as this mode plays them."""
        if self.planner_mode is PlannerMode.PAPER:
            return co, ccc
        return for_traffic(co), ccc.with_values({"maneuver.planner_mode": self.planner_mode.value})


def mode_scenario(co: CoScenario, mode: RunMode) -> CoScenario:
    """The scenario a mode runs: a baseline's own lane changing for every vehicle, else the
    scenario's. A baseline the scenario does not state is refused."""
    baselines = {
        RunMode.LC2013_TUNED: co.baselines.lc2013_tuned,
        RunMode.SL2015: co.baselines.sl2015,
    }
    if mode not in baselines:
        return co
    lane_change = baselines[mode]
    if lane_change is None:
        raise ScenarioError(
            f"scenario {co.meta.name} has no [baselines.{mode.value}] for mode {mode.value}"
        )
    return co.with_lane_change(lane_change)


@dataclass
class ModeRun:
    mode: RunMode
    log: RunLog
    clock: Any
    summary: dict[str, Any]
    regions: dict[str, list[RegionCostRead]] = field(default_factory=dict)
    """Each region's closed instants in this run (an SP mode's), the run's time on
    ``time_s`` (the SP's clock less the run's offset)."""


def run_modes(
    co: CoScenario,
    ccc: Scenario,
    folder: Path,
    modes: list[RunMode],
    service: Service | None,
    api: Api = Api.LIBSUMO,
    progress: Callable[[str, float], None] | None = None,
    keep_trajectories: bool = True,
    offset_s: float = 0.0,
) -> list[ModeRun]:
    """Every mode in turn; SUMO's files and each mode's outputs under ``folder/<mode>``.
    ``offset_s``: the SP's clock at the first SP mode's start (past any earlier run's on
    the same service; each SP mode moves it past its own run)."""
    sumo = find_sumo(api)
    specs = placed_specs(co) + demand_specs(co)
    scenarios = {mode: mode_scenario(co, mode) for mode in modes}  # refused before any run
    runs: list[ModeRun] = []
    stamp = secrets.token_hex(2)
    for mode in modes:
        target, co = folder / mode.value, scenarios[mode]
        files = write_files(co, sumo, specs, target)
        command = sumo_command(co, sumo, files, target)
        uses_sp = mode.controller_mode is not None
        if uses_sp and service is None:
            raise ValueError(f"mode {mode.value} needs a service")
        played, ccc_played = mode.scenarios(co, ccc)
        bridge = Bridge(
            played,
            ccc_played,
            Traffic(
                sumo.module, co.road.lane_width_m, co.road.origin_m, co.road.onramp is not None
            ),
            specs,
            service if uses_sp else None,
            mode.controller_mode or ControllerMode.BOTH,
            mode.planner_mode,
            tag=f"{mode.value}-{stamp}",
            offset_s=offset_s,
            progress=_per_mode(progress, mode),
        )
        bridge.log.keep_trajectories = keep_trajectories
        car, truck = co.types.car.width_m, co.types.truck.width_m
        bridge.log.widths_m = {"CAV": car, "HDV": car, "obstacle": truck}
        log = bridge.run(command)
        log.read_statistics(target / "statistics.xml")
        summary = log.summary(co.sumo.duration_s)
        summary.update(energy_summary(read_trips(target / "tripinfo.xml")))
        regions = region_costs(service, offset_s, co.sumo.duration_s) if uses_sp else {}
        summary["regions"] = {r: region_summary(rows) for r, rows in regions.items()}
        (target / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        runs.append(ModeRun(mode, log, bridge.clock, summary, regions))
        if uses_sp:
            offset_s += co.sumo.duration_s + RUN_GAP_S
    return runs


def region_costs(
    service: Service | None, offset_s: float, duration_s: float
) -> dict[str, list[RegionCostRead]]:
    """Each region's instants closed within the run (``[offset_s, offset_s +
    duration_s]`` on the SP's clock), their times the run's."""
    if service is None:
        return {}
    found = {}
    for region in service.auditor.regions():
        rows = [
            row.model_copy(update={"time_s": round(row.time_s - offset_s, 6)})
            for row in service.auditor.all_region_costs(region.region_id)
            if offset_s <= row.time_s <= offset_s + duration_s
        ]
        if rows:
            found[region.region_id] = rows
    return found


def region_summary(rows: list[RegionCostRead]) -> dict[str, Any]:
    """A region's C(k) over a run: instants closed, C at the first and after the last,
    its largest, and how many agents moved it at an instant on average."""
    return {
        "instants": len(rows),
        "cost_first": rows[0].cost_before,
        "cost_last": rows[-1].cost_after,
        "cost_max": max(max(r.cost_before, r.cost_after) for r in rows),
        "movers_mean": sum(len(r.movers) for r in rows) / len(rows),
    }


def _per_mode(
    progress: Callable[[str, float], None] | None, mode: RunMode
) -> Callable[[float], None] | None:
    if progress is None:
        return None
    report = progress
    return lambda t: report(mode.value, t)


@contextmanager
def co_service(
    ccc: Scenario,
    folder: Path,
    server: str | None,
    tokens: tuple[str, str] | None,
    view: bool = False,
) -> Iterator[Service]:
    """An embedded service on the co-simulation's CCC parameters, or the one at
    ``server`` (whose parameters are its own); ``view``: where to watch it (``/live``)."""
    from sim_client.connect import announce, hold

    if server is not None:
        assert tokens is not None
        with Service.connect(server, *tokens) as service:
            service.operator.config()  # the operator's token checked before any work
            if view:
                announce(server, None)
            yield service
        return
    from sim_client.embedded import embedded_server

    path = folder / "ccc_scenario.json"
    path.write_text(json.dumps(ccc.model_dump(mode="json"), indent=2) + "\n")
    settings = {**EMBEDDED_SETTINGS, "CCC_SCENARIO_PATH": str(path)}
    with embedded_server(environment=settings) as embedded:
        with Service.connect(embedded.url, embedded.operator_token, embedded.auditor_token) as s:
            if view:
                announce(embedded.url, embedded.auditor_token)
            yield s
            if view:
                hold()


def sumo_version(api: Api = Api.LIBSUMO) -> Sumo:
    return find_sumo(api)
