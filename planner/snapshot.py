"""Snapshots of a lane-changing process: everything the SP needs between two ticks, as
plain JSON-able data, so that a restarted process (or another replica) continues the same
maneuver and the same feedback loop exactly.

>>> data = snapshot(process)                                   # doctest: +SKIP
>>> process = restore(data, params, vehicles, planner, lateral)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from planner.compliance import ComplianceState
from planner.maneuver import LaneChangeProcess, ManeuverParams, VehicleInfo
from planner.merging import MergePlanner
from planner.options import PairOption
from planner.problems import LateralResult, LateralSolver, SolveStatus
from planner.record import Phase, TrajectoryRecord
from planner.vehicles import LateralTrajectory, LongitudinalTrajectory, VehicleKind

VERSION = 2
"""2: the compliance state in the vocabulary of ``planner.record`` (1 used local_cost,
mbar, probability, measured and errors); ``restore`` reads both."""


def _number(value: float) -> float | None:
    return value if math.isfinite(value) else None


def trajectory_to_dict(traj: LongitudinalTrajectory) -> dict[str, Any]:
    return asdict(TrajectoryRecord.of(traj))


def trajectory_from_dict(data: dict[str, Any]) -> LongitudinalTrajectory:
    return TrajectoryRecord(**data).trajectory()


def _lateral_to_dict(result: LateralResult) -> dict[str, Any]:
    traj = result.trajectory
    assert traj is not None
    return {
        "cost": result.cost,
        "solve_time_s": result.solve_time_s,
        "start_s": traj.start_s,
        "step_s": traj.step_s,
        "speed_mps": traj.speed_mps,
        "states": traj.states.tolist(),
        "steer_rad": traj.steer_rad.tolist(),
    }


def _lateral_from_dict(data: dict[str, Any]) -> LateralResult:
    traj = LateralTrajectory(
        float(data["start_s"]),
        float(data["step_s"]),
        float(data["speed_mps"]),
        np.asarray(data["states"], dtype=float),
        np.asarray(data["steer_rad"], dtype=float),
    )
    return LateralResult(
        SolveStatus.OPTIMAL, float(data["cost"]), traj, float(data["solve_time_s"])
    )


def _pair_to_dict(pair: PairOption) -> dict[str, Any]:
    return {
        "index": pair.index,
        "front_id": pair.front_id,
        "rear_id": pair.rear_id,
        "status": pair.status.value,
        "cost": _number(pair.cost),
        "human_count": pair.human_count,
    }


def _pair_from_dict(data: dict[str, Any]) -> PairOption:
    cost = data["cost"]
    return PairOption(
        int(data["index"]),
        data["front_id"],
        data["rear_id"],
        SolveStatus(data["status"]),
        math.inf if cost is None else float(cost),
        int(data["human_count"]),
    )


_COMPLIANCE_MAPS = (
    "individual_cost",
    "compliance_avg",
    "compliance_probability",
    "compliance",
    "error",
)
_VERSION_1_NAMES = {
    "local_cost": "individual_cost",
    "mbar": "compliance_avg",
    "probability": "compliance_probability",
    "measured": "compliance",
    "errors": "error",
}


def compliance_to_dict(state: ComplianceState) -> dict[str, Any]:
    return {"k": state.k, "global_cost": state.global_cost} | {
        name: dict(getattr(state, name)) for name in _COMPLIANCE_MAPS
    }


def compliance_from_dict(data: dict[str, Any], version: int = VERSION) -> ComplianceState:
    if version == 1:
        data = {_VERSION_1_NAMES.get(key, key): value for key, value in data.items()}
    maps = {name: {k: float(v) for k, v in data[name].items()} for name in _COMPLIANCE_MAPS}
    return ComplianceState(k=int(data["k"]), global_cost=float(data["global_cost"]), **maps)


def snapshot(process: LaneChangeProcess) -> dict[str, Any]:
    """The process's state between ticks, with each participant's desired speed and q_i as
    they were when the maneuver started (the maneuver keeps them to its end). The
    scenario's parameters are not included."""
    return {
        "version": VERSION,
        "cav_id": process.cav_id,
        "obstacle_id": process.obstacle_id,
        "start_s": process.start_s,
        "k": process.k,
        "phase": process.phase.value,
        "numbering": dict(process.numbering),
        "pair": None if process.pair is None else _pair_to_dict(process.pair),
        "locked_pair": None if process.locked_pair is None else list(process.locked_pair),
        "references": {vid: trajectory_to_dict(t) for vid, t in process.references.items()},
        "lateral": None if process.lateral is None else _lateral_to_dict(process.lateral),
        "lateral_start_s": process.lateral_start_s,
        "compliance": compliance_to_dict(process.compliance.state),
        "vehicles": [
            {
                "vehicle_id": info.vehicle_id,
                "kind": info.kind.value,
                "desired_speed_mps": info.desired_speed_mps,
                "proclivity": info.proclivity,
                "measured": info.measured,
            }
            for info in process.info.values()
        ],
    }


def vehicles_of(data: dict[str, Any]) -> list[VehicleInfo] | None:
    """The participants stored in a snapshot (None for one written without them)."""
    stored = data.get("vehicles")
    if stored is None:
        return None
    return [
        VehicleInfo(
            str(v["vehicle_id"]),
            VehicleKind(v["kind"]),
            float(v["desired_speed_mps"]),
            float(v["proclivity"]),
            bool(v.get("measured", True)),
        )
        for v in stored
    ]


def restore(
    data: dict[str, Any],
    params: ManeuverParams,
    vehicles: Sequence[VehicleInfo] | None = None,
    planner: MergePlanner | None = None,
    lateral_ocp: LateralSolver | None = None,
) -> LaneChangeProcess:
    """A process that continues exactly where the snapshotted one stopped; ``vehicles``
    defaults to the participants stored in the snapshot."""
    version = data.get("version")
    if version not in (1, VERSION):
        raise ValueError(f"unsupported snapshot version {version!r}")
    if vehicles is None:
        vehicles = vehicles_of(data)
        if vehicles is None:
            raise ValueError("the snapshot lists no vehicles: pass them")
    process = LaneChangeProcess(
        params,
        data["cav_id"],
        data["obstacle_id"],
        vehicles,
        float(data["start_s"]),
        planner,
        lateral_ocp,
        compliance_from_dict(data["compliance"], version),
    )
    process.k = int(data["k"])
    process.phase = Phase(data["phase"])
    process.numbering = {k: int(v) for k, v in data["numbering"].items()}
    process.pair = None if data["pair"] is None else _pair_from_dict(data["pair"])
    locked = data["locked_pair"]
    process.locked_pair = None if locked is None else (locked[0], locked[1])
    process.references = {vid: trajectory_from_dict(t) for vid, t in data["references"].items()}
    process.lateral = None if data["lateral"] is None else _lateral_from_dict(data["lateral"])
    process.lateral_start_s = data["lateral_start_s"]
    return process
