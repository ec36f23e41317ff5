"""Snapshots of a lane-changing process: everything the SP needs between two ticks, as
plain JSON-able data, so that a restarted process (or another replica) continues the same
maneuver and the same feedback loop exactly.

>>> data = snapshot(process)                                   # doctest: +SKIP
>>> process = restore(data, params, vehicles, planner, lateral)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from planner.compliance import ComplianceState
from planner.maneuver import LaneChangeProcess, ManeuverParams, Phase, VehicleInfo
from planner.merging import MergePlanner, PairOption
from planner.ocp import LateralOcp, LateralResult, LateralTrajectory, SolveStatus
from planner.vehicles import LongitudinalTrajectory, VehicleKind

VERSION = 1


def _number(value: float) -> float | None:
    return value if math.isfinite(value) else None


def trajectory_to_dict(traj: LongitudinalTrajectory) -> dict[str, Any]:
    return {
        "start_s": traj.start_s,
        "step_s": traj.step_s,
        "x0_m": traj.x0_m,
        "v0_mps": traj.v0_mps,
        "accel_mps2": [float(u) for u in traj.accel_mps2],
    }


def trajectory_from_dict(data: dict[str, Any]) -> LongitudinalTrajectory:
    return LongitudinalTrajectory(
        float(data["start_s"]),
        float(data["step_s"]),
        float(data["x0_m"]),
        float(data["v0_mps"]),
        np.asarray(data["accel_mps2"], dtype=float),
    )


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


def compliance_to_dict(state: ComplianceState) -> dict[str, Any]:
    return {
        "k": state.k,
        "global_cost": state.global_cost,
        "local_cost": dict(state.local_cost),
        "mbar": dict(state.mbar),
        "probability": dict(state.probability),
        "measured": dict(state.measured),
        "errors": dict(state.errors),
    }


def compliance_from_dict(data: dict[str, Any]) -> ComplianceState:
    return ComplianceState(
        k=int(data["k"]),
        global_cost=float(data["global_cost"]),
        local_cost={k: float(v) for k, v in data["local_cost"].items()},
        mbar={k: float(v) for k, v in data["mbar"].items()},
        probability={k: float(v) for k, v in data["probability"].items()},
        measured={k: float(v) for k, v in data["measured"].items()},
        errors={k: float(v) for k, v in data["errors"].items()},
    )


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
        )
        for v in stored
    ]


def restore(
    data: dict[str, Any],
    params: ManeuverParams,
    vehicles: Sequence[VehicleInfo] | None = None,
    planner: MergePlanner | None = None,
    lateral_ocp: LateralOcp | None = None,
) -> LaneChangeProcess:
    """A process that continues exactly where the snapshotted one stopped; ``vehicles``
    defaults to the participants stored in the snapshot."""
    if data.get("version") != VERSION:
        raise ValueError(f"unsupported snapshot version {data.get('version')!r}")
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
        compliance_from_dict(data["compliance"]),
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
