"""Scenario files: TOML validated by pydantic, turned into the planner's typed parameters.

A scenario has any number M >= 1 of fast-lane vehicles (any CAV/HDV mix), one merging CAV
(``role = "merging"``) in the slow lane and one slow vehicle (``kind = "obstacle"``) ahead
of it. ``meta.chosen`` lists the values the paper leaves open (checked to name real fields).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from planner.compliance import (
    AgentAverage,
    ComplianceMeasure,
    ComplianceParams,
    ControllerMode,
)
from planner.maneuver import ManeuverParams, VehicleInfo
from planner.merging import PlannerMode, PlannerParams
from planner.problems import SolverKind, SolverSettings
from planner.vehicles import (
    FAST_LANE,
    SLOW_LANE,
    SafetyParams,
    VehicleKind,
    VehicleLimits,
    VehicleState,
    lane_index,
)
from sim.drivers import DriverModel
from sim.learning_mode import Learning
from sim.traffic_mode import Traffic

LANE_CENTRE_TOLERANCE_M = 1e-3
"""How far from a lane centre a vehicle may start."""
SCENARIOS = Path(str(resources.files("sim.scenarios")))
"""The folder of the scenarios shipped with the package."""
PAPER_SCENARIO = SCENARIOS / "paper.toml"


class ScenarioError(ValueError):
    """A scenario file that cannot be read or does not validate."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Meta(_Strict):
    name: str
    description: str = ""
    chosen: list[str] = Field(default_factory=list)


class Road(_Strict):
    lane_width_m: float = Field(gt=0)
    wheelbase_m: float = Field(gt=0)


class Limits(_Strict):
    speed_min_mps: float = Field(gt=0)
    speed_max_mps: float = Field(gt=0)
    accel_min_mps2: float = Field(lt=0)
    accel_max_mps2: float = Field(gt=0)
    steer_max_rad: float = Field(gt=0, lt=math.pi / 2)
    lateral_accel_max_mps2: float = Field(default=4.0, gt=0)

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.speed_min_mps >= self.speed_max_mps:
            raise ValueError("speed_min_mps must be below speed_max_mps")
        return self


class Safety(_Strict):
    reaction_time_s: float = Field(ge=0)
    standstill_gap_m: float = Field(ge=0)


class Weights(_Strict):
    alpha_t: float = Field(gt=0)
    alpha_u: float = Field(gt=0)
    alpha_v: float = Field(ge=0)
    alpha_phi: float = Field(gt=0)


class Maneuver(_Strict):
    sampling_period_s: float = Field(gt=0, le=1.0)
    maneuver_time_max_s: float = Field(gt=0, le=120.0)
    speed_tolerance_mps: float = Field(gt=0)
    horizon_min_s: float = Field(gt=0)
    sensor_rear_m: float = Field(ge=0)
    sensor_front_m: float = Field(ge=0)
    intervals: int = Field(ge=2, le=200)
    keep_lane_horizon_s: float = Field(default=3.0, gt=0, le=60.0)
    reselect_pair: bool = True
    solver: SolverKind = SolverKind.FAST
    """OCP solvers: "ipopt" (the reference) or "fast" (planner.fast, the same problems)."""
    planner_mode: PlannerMode = PlannerMode.PAPER
    """The paper's planner, or its traffic mode (the ``[traffic]`` section's values)."""


class Compliance(_Strict):
    alpha: float = Field(gt=0)
    beta: float = Field(gt=0)
    gamma: float = Field(gt=0, lt=1)
    q_star: float = Field(ge=0, le=1)
    w_q: float = Field(ge=0, le=1)
    w_c: float = Field(ge=0, le=1)
    w_i: float = Field(ge=0, le=1)
    e_max: float = Field(gt=0)
    global_cost_initial: float = 0.0
    individual_cost_initial: float = 0.0
    compliance_avg_initial: float = Field(default=1.0, ge=0, le=1)
    average_over: AgentAverage = AgentAverage.ALL
    measure: ComplianceMeasure = ComplianceMeasure.MICROSCOPIC


class Vehicle(_Strict):
    id: str = Field(min_length=1, max_length=64)
    kind: Literal["CAV", "HDV", "obstacle"]
    role: Literal["fast_lane", "merging"] = "fast_lane"
    x_m: float
    y_m: float
    heading_rad: float = 0.0
    speed_mps: float = Field(gt=0)
    desired_speed_mps: float | None = Field(default=None, gt=0)
    """Defaults to the initial speed (the paper's choice for HDVs)."""
    proclivity: float = Field(default=1.0, ge=0, le=1)
    """q_i; only human drivers use it."""
    response_weights: tuple[float, float] | None = None
    """(w_c, w_i) with which this driver reacts to the costs (default: the scenario's); a
    stubborn driver reacts little. The SP does not know them: it assumes the scenario's."""

    @field_validator("response_weights")
    @classmethod
    def _weights_in_unit_interval(cls, value: tuple[float, float] | None) -> Any:
        if value is not None and not all(0.0 <= w <= 1.0 for w in value):
            raise ValueError("response weights must lie in [0, 1]")
        return value

    def driver_model(self, compliance: Compliance) -> DriverModel | None:
        """How this vehicle's driver turns published costs into P (None for a CAV)."""
        if self.kind != "HDV":
            return None
        w_c, w_i = self.response_weights or (compliance.w_c, compliance.w_i)
        return DriverModel(self.proclivity, compliance.w_q, w_c, w_i)

    @property
    def desired(self) -> float:
        return self.speed_mps if self.desired_speed_mps is None else self.desired_speed_mps

    def state(self) -> VehicleState:
        return VehicleState(self.x_m, self.y_m, self.heading_rad, self.speed_mps)


class Scenario(_Strict):
    meta: Meta
    road: Road
    limits: Limits
    safety: Safety
    weights: Weights
    maneuver: Maneuver
    compliance: Compliance
    vehicles: list[Vehicle] = Field(min_length=3)
    traffic: Traffic = Field(default_factory=Traffic)
    learning: Learning = Field(default_factory=Learning)

    @field_validator("vehicles")
    @classmethod
    def _unique_ids(cls, vehicles: list[Vehicle]) -> list[Vehicle]:
        ids = [v.id for v in vehicles]
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        if duplicates:
            raise ValueError(f"duplicate vehicle ids {duplicates}")
        return vehicles

    @model_validator(mode="after")
    def _roles(self) -> Self:
        merging = [v for v in self.vehicles if v.role == "merging"]
        obstacles = [v for v in self.vehicles if v.kind == "obstacle"]
        fast = self.fast_lane
        if len(merging) != 1 or merging[0].kind != "CAV":
            raise ValueError("exactly one vehicle must be the merging CAV (role = 'merging')")
        if len(obstacles) != 1:
            raise ValueError("exactly one vehicle must be the slow obstacle (kind = 'obstacle')")
        if not fast:
            raise ValueError("the fast lane needs at least one vehicle (M >= 1)")
        lane = self.road.lane_width_m
        c, u = merging[0], obstacles[0]
        if lane_index(c.y_m, lane) != SLOW_LANE or lane_index(u.y_m, lane) != SLOW_LANE:
            raise ValueError("C and U start in the slow lane (-l/2 <= y < l/2)")
        if u.x_m <= c.x_m:
            raise ValueError("the obstacle U must be ahead of C")
        for v in fast:
            if lane_index(v.y_m, lane) != FAST_LANE:
                raise ValueError(f"fast-lane vehicle {v.id} must start in the fast lane")
        for v in self.vehicles:
            if v.kind != "obstacle" and not (
                self.limits.speed_min_mps <= v.speed_mps <= self.limits.speed_max_mps
            ):
                raise ValueError(
                    f"vehicle {v.id}: initial speed {v.speed_mps:g} m/s outside "
                    f"[v_min, v_max] = [{self.limits.speed_min_mps:g}, "
                    f"{self.limits.speed_max_mps:g}] m/s"
                )
        self._check_lane_centres()
        self._check_safe_gaps()
        self._check_chosen()
        return self

    def _check_lane_centres(self) -> None:
        """Every vehicle starts on a lane centre (y = 0 or l, within a millimetre)."""
        lane = self.road.lane_width_m
        for v in self.vehicles:
            centre = lane_index(v.y_m, lane) * lane
            if abs(v.y_m - centre) > LANE_CENTRE_TOLERANCE_M:
                raise ValueError(
                    f"vehicle {v.id}: y_m = {v.y_m:g} is off the lane centres "
                    f"(0 and {lane:g} m: the slow and the fast lane)"
                )

    def _check_safe_gaps(self) -> None:
        """In each lane, every vehicle starts at least the safe gap d(v) = phi v + delta
        (eq. 11, its own speed) behind the vehicle ahead of it."""
        safety = SafetyParams(self.safety.reaction_time_s, self.safety.standstill_gap_m)
        lanes: dict[int, list[Vehicle]] = {}
        for v in self.vehicles:
            lanes.setdefault(lane_index(v.y_m, self.road.lane_width_m), []).append(v)
        for vehicles in lanes.values():
            ordered = sorted(vehicles, key=lambda v: v.x_m, reverse=True)
            for front, rear in zip(ordered, ordered[1:], strict=False):
                gap, needed = front.x_m - rear.x_m, float(safety.distance_m(rear.speed_mps))
                if gap < needed:
                    raise ValueError(
                        f"vehicles {front.id} and {rear.id} start {gap:g} m apart in one "
                        f"lane, under the safe gap d(v) = phi v + delta = {needed:g} m of "
                        f"{rear.id} at {rear.speed_mps:g} m/s"
                    )

    def _check_chosen(self) -> None:
        for entry in self.meta.chosen:
            section, _, name = entry.partition(".")
            if section == "vehicles":
                if name not in {v.id for v in self.vehicles}:
                    raise ValueError(f"meta.chosen names unknown vehicle {name!r}")
                continue
            block = getattr(self, section, None)
            if not isinstance(block, BaseModel) or name not in type(block).model_fields:
                raise ValueError(f"meta.chosen names unknown field {entry!r}")

    # -- views -------------------------------------------------------------------------

    @property
    def fast_lane(self) -> list[Vehicle]:
        return [v for v in self.vehicles if v.role == "fast_lane" and v.kind != "obstacle"]

    @property
    def merging(self) -> Vehicle:
        return next(v for v in self.vehicles if v.role == "merging")

    @property
    def obstacle(self) -> Vehicle:
        return next(v for v in self.vehicles if v.kind == "obstacle")

    def vehicle(self, vehicle_id: str) -> Vehicle:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise KeyError(vehicle_id)

    def with_values(self, values: dict[str, Any], source: str = "") -> Scenario:
        """The scenario with fields replaced, validated exactly like a file.

        Keys are dotted paths: ``compliance.e_max``, ``maneuver.solver``, or
        ``vehicles.<id>.<field>`` (by vehicle id): ``{"vehicles.4.proclivity": 0.5}``.
        """
        data = self.model_dump(mode="json")
        for path, value in values.items():
            set_field(data, path, value)
        return parse_scenario(data, source or self.meta.name)

    def with_proclivity(self, vehicle_id: str, proclivity: float) -> Scenario:
        """The same scenario with vehicle ``vehicle_id``'s q_i (validated: an unknown id or
        a q outside [0, 1] is refused)."""
        return self.with_values({f"vehicles.{vehicle_id}.proclivity": proclivity})

    def with_solver(self, solver: SolverKind | str) -> Scenario:
        """The same scenario solved by another solver (``"ipopt"`` or ``"fast"``)."""
        return self.with_values({"maneuver.solver": str(SolverKind(solver).value)})

    def limits_params(self) -> VehicleLimits:
        lim = self.limits
        return VehicleLimits(
            lim.speed_min_mps,
            lim.speed_max_mps,
            lim.accel_min_mps2,
            lim.accel_max_mps2,
            lim.steer_max_rad,
        )

    def planner_params(self) -> PlannerParams:
        m, w = self.maneuver, self.weights
        return PlannerParams(
            limits=self.planner_limits(),
            safety=SafetyParams(self.safety.reaction_time_s, self.safety.standstill_gap_m),
            alpha_t=w.alpha_t,
            alpha_u=w.alpha_u,
            alpha_v=w.alpha_v,
            speed_tolerance_mps=m.speed_tolerance_mps,
            maneuver_time_max_s=m.maneuver_time_max_s,
            horizon_min_s=m.horizon_min_s,
            sensor_rear_m=m.sensor_rear_m,
            sensor_front_m=m.sensor_front_m,
            keep_lane_horizon_s=m.keep_lane_horizon_s,
            settings=SolverSettings(intervals=m.intervals),
            solver=m.solver,
            mode=m.planner_mode,
            traffic=self.traffic.params(),
        )

    def planner_limits(self) -> VehicleLimits:
        """Eq. 10's bounds as the planner applies them (the traffic mode's v_min)."""
        limits = self.limits_params()
        if self.maneuver.planner_mode is PlannerMode.TRAFFIC:
            return replace(limits, speed_min_mps=self.traffic.speed_min_mps)
        return limits

    def compliance_params(self) -> ComplianceParams:
        return ComplianceParams(**self.compliance.model_dump())

    def maneuver_params(self, mode: ControllerMode = ControllerMode.BOTH) -> ManeuverParams:
        return ManeuverParams(
            planner=self.planner_params(),
            compliance=self.compliance_params(),
            mode=mode,
            sampling_period_s=self.maneuver.sampling_period_s,
            lane_width_m=self.road.lane_width_m,
            wheelbase_m=self.road.wheelbase_m,
            alpha_phi=self.weights.alpha_phi,
            reselect_pair=self.maneuver.reselect_pair,
            lateral_accel_max_mps2=self.limits.lateral_accel_max_mps2,
        )

    def vehicle_infos(self) -> list[VehicleInfo]:
        return [
            VehicleInfo(v.id, VehicleKind(v.kind), v.desired, v.proclivity) for v in self.vehicles
        ]


def set_field(data: dict[str, Any], path: str, value: Any) -> None:
    """Set ``path`` (``section.field`` or ``vehicles.<id>.field``) in a scenario's data;
    an unknown section, field or vehicle id is a ``ScenarioError``."""
    parts = path.split(".")
    if parts[0] == "vehicles":
        if len(parts) != 3:
            raise ScenarioError(f"{path}: a vehicle's field is vehicles.<id>.<field>")
        found = [v for v in data["vehicles"] if v["id"] == parts[1]]
        if not found:
            ids = ", ".join(v["id"] for v in data["vehicles"])
            raise ScenarioError(f"{path}: no vehicle {parts[1]!r} (the vehicles: {ids})")
        target, name, fields = found[0], parts[2], Vehicle.model_fields
    else:
        section = Scenario.model_fields.get(parts[0])
        block = section.annotation if section is not None else None
        if len(parts) != 2 or not (isinstance(block, type) and issubclass(block, BaseModel)):
            sections = ", ".join(n for n in Scenario.model_fields if n != "vehicles")
            raise ScenarioError(
                f"{path}: not a scenario field (section.field, with a section of "
                f"{sections}; or vehicles.<id>.<field>)"
            )
        target, name, fields = data[parts[0]], parts[1], block.model_fields
    if name not in fields:
        raise ScenarioError(f"{path}: unknown field {name!r} (known: {', '.join(fields)})")
    target[name] = value


def _location(loc: tuple[Any, ...], data: Any) -> str:
    """A pydantic error location in the file's terms: a vehicle by its id, not its index."""
    parts = [str(p) for p in loc]
    if len(loc) >= 2 and loc[0] == "vehicles" and isinstance(loc[1], int):
        vehicles = data.get("vehicles") if isinstance(data, dict) else None
        if isinstance(vehicles, list) and loc[1] < len(vehicles):
            entry = vehicles[loc[1]]
            vid = entry.get("id") if isinstance(entry, dict) else None
            parts[1] = f"[id={vid}]" if vid is not None else f"[#{loc[1] + 1}]"
            return "vehicles" + ".".join(parts[1:])
    return ".".join(parts)


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{_location(tuple(err['loc']), data)}: {err['msg'].removeprefix('Value error, ')}"
            if err["loc"]
            else err["msg"].removeprefix("Value error, ")
            for err in exc.errors()
        )
        raise ScenarioError(f"{source}: {problems}") from None


def bundled_scenarios() -> list[str]:
    """The names of the scenarios shipped with the package."""
    return sorted(p.stem for p in SCENARIOS.glob("*.toml"))


def scenario_path(path_or_name: str | Path) -> Path:
    """A scenario file's path: the path given, or the shipped scenario of that name
    (``paper`` is ``sim/scenarios/paper.toml``) when no such file exists."""
    path = Path(path_or_name)
    if not path.exists() and path.parent == Path(".") and path.stem in bundled_scenarios():
        return SCENARIOS / f"{path.stem}.toml"
    return path


def load_scenario(path: str | Path = PAPER_SCENARIO) -> Scenario:
    """Read and validate a scenario file, TOML (or the JSON a results folder holds, its
    ``scenario.json``), or a shipped one by name; errors name the file and the field."""
    path = scenario_path(path)
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except FileNotFoundError:
        shipped = ", ".join(bundled_scenarios())
        raise ScenarioError(
            f"{path}: no such scenario file (shipped scenarios, by name: {shipped})"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a scenario is a table of sections")
    return parse_scenario(data, str(path))


def _random_fast_lane(
    rng: np.random.Generator, count: int, cav_share: float, base: Scenario
) -> tuple[list[dict[str, Any]], float]:
    """The fast lane of a random draw, back to front, and its length."""
    lane = base.road.lane_width_m
    phi, delta = base.safety.reaction_time_s, base.safety.standstill_gap_m
    vehicles: list[dict[str, Any]] = []
    x = 0.0
    speeds = rng.uniform(24.0, 30.0, count)
    for index in reversed(range(count)):
        speed = float(speeds[index])
        cav = bool(rng.random() < cav_share)
        entry: dict[str, Any] = {
            "id": str(index + 1),
            "kind": "CAV" if cav else "HDV",
            "x_m": round(x, 3),
            "y_m": lane,
            "speed_mps": round(speed, 3),
        }
        if cav:
            entry["desired_speed_mps"] = 30.0
        else:
            entry["proclivity"] = round(float(rng.uniform(0.0, 1.0)), 3)
        vehicles.append(entry)
        x += phi * 30.0 + delta + float(rng.uniform(5.0, 30.0))
    return vehicles, x


def random_scenario(
    seed: int,
    fast_lane_count: int,
    cav_share: float = 0.5,
    base: Scenario | None = None,
) -> Scenario:
    """A reproducible random traffic draw on the paper's parameters.

    ``fast_lane_count`` = M vehicles spaced at least d(v) + 5 m apart at 24-30 m/s, each a CAV
    with probability ``cav_share`` (an HDV otherwise, proclivity uniform in [0, 1]); C starts
    at 22-25 m/s somewhere beside the fast-lane platoon, U 40-60 m ahead of it at 20-23 m/s.
    Not every draw is feasible: that is part of what it is for.
    """
    if seed < 0:
        raise ValueError("the seed must be a non-negative integer")
    if fast_lane_count < 1:
        raise ValueError("M must be at least 1")
    if not 0.0 <= cav_share <= 1.0:
        raise ValueError("cav_share must lie in [0, 1]")
    base = base or load_scenario()
    rng = np.random.default_rng(seed)
    vehicles, span = _random_fast_lane(rng, fast_lane_count, cav_share, base)
    c_x = float(rng.uniform(0.0, max(span - 20.0, 1.0)))
    vehicles.append(
        {
            "id": "C",
            "kind": "CAV",
            "role": "merging",
            "x_m": round(c_x, 3),
            "y_m": 0.0,
            "speed_mps": round(float(rng.uniform(22.0, 25.0)), 3),
            "desired_speed_mps": 30.0,
        }
    )
    vehicles.append(
        {
            "id": "U",
            "kind": "obstacle",
            "x_m": round(c_x + float(rng.uniform(40.0, 60.0)), 3),
            "y_m": 0.0,
            "speed_mps": round(float(rng.uniform(20.0, 23.0)), 3),
        }
    )
    data = base.model_dump(mode="json")
    data["meta"] = {
        "name": f"random-{seed}-M{fast_lane_count}",
        "description": "random draw",
        "chosen": [],
    }
    data["vehicles"] = vehicles
    data["maneuver"]["sensor_rear_m"] = max(base.maneuver.sensor_rear_m, span + 100.0)
    data["maneuver"]["sensor_front_m"] = max(base.maneuver.sensor_front_m, span + 100.0)
    return parse_scenario(data, f"random scenario {seed}")


TRAFFIC_JITTER = {"x_m": 3.0, "speed_mps": 0.5}
"""How far a seeded draw of the traffic scenario moves each of its traffic vehicles (5, 6
and 7) from the file's values, at most: uniform in [-a, a]."""


def traffic_scenario(seed: int, base: Scenario | None = None) -> Scenario:
    """A seeded draw of the ``traffic`` scenario: its traffic vehicles (the ones that leave
    and join S(t)) placed and paced uniformly within ``TRAFFIC_JITTER`` of the file's
    values, and the human drivers' proclivities q_i uniform in [0, 1]; the paper's vehicles,
    C and U as in the file. Small enough that they still leave and join mid-maneuver."""
    if seed < 0:
        raise ValueError("the seed must be a non-negative integer")
    base = base or load_scenario("traffic")
    rng = np.random.default_rng(seed)
    paper = {v.id for v in load_scenario().vehicles}
    for _ in range(TRAFFIC_DRAWS):
        data = _jittered(base, paper, rng)
        data["meta"] = dict(data["meta"]) | {
            "name": f"traffic-{seed}",
            "description": f"the traffic scenario, seed {seed}: its traffic vehicles jittered",
        }
        try:
            return parse_scenario(data, f"traffic scenario {seed}")
        except ScenarioError:
            continue  # a draw that breaks a safe gap: the seed's next draw
    raise ScenarioError(f"traffic scenario {seed}: no valid draw in {TRAFFIC_DRAWS} tries")


TRAFFIC_DRAWS = 1000
"""Draws of one seed tried for a valid scenario (each jittered vehicle keeps its safe gap);
a draw is refused about one time in five, so the bound is never reached in practice."""


def _jittered(base: Scenario, paper: set[str], rng: np.random.Generator) -> dict[str, Any]:
    data = base.model_dump(mode="json")
    for vehicle in data["vehicles"]:
        if vehicle["id"] in paper:
            continue
        for name, spread in TRAFFIC_JITTER.items():
            vehicle[name] = round(vehicle[name] + float(rng.uniform(-spread, spread)), 3)
        if vehicle["kind"] == "HDV":
            vehicle["proclivity"] = round(float(rng.uniform(0.0, 1.0)), 3)
    return data


def named_scenario(name: str, seed: int | None = None) -> Scenario:
    """A shipped scenario or a file by ``name``; ``random`` and ``traffic`` drawn with
    ``seed`` (``random`` with 0 when none is given, ``traffic`` as its file)."""
    if name == "random":
        return random_scenario(0 if seed is None else seed, 5, 0.5, load_scenario())
    if name == "traffic" and seed is not None:
        return traffic_scenario(seed)
    return load_scenario(name)
