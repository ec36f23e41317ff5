"""Co-simulation scenarios: TOML files validated by pydantic, every value stated.

A scenario names the road (a straight two-lane highway, optionally with the slow lane
ending: a lane drop; or a two-lane main road with an on-ramp whose acceleration lane is
the slow lane), SUMO's settings, the vehicle types, and either hand-placed vehicles
(the paper's platoon) or a seeded demand (flows, CAV share, the human drivers' q drawn
from a stated distribution), and the CCC parameters the SP and the human drivers use: a
CCC scenario of ``sim/scenarios`` with overrides. Lane 0 is the slow lane, lane 1 the
fast lane; x is the distance along the road from its start; the SP's y is lane x lane
width (plus the lateral offset in the lane).
"""

from __future__ import annotations

import tomllib
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sim.scenario import Scenario, ScenarioError, load_scenario, scenario_path

SUMO_SCENARIOS = Path(str(resources.files("sim_client.sumo.scenarios")))
"""The co-simulation scenarios shipped with the package."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Meta(_Strict):
    name: str
    description: str = ""
    seed: int = Field(ge=0, le=2**31 - 1)
    """Seeds SUMO (--seed), the demand and the drivers' q."""


class Ccc(_Strict):
    scenario: str = "paper"
    """The CCC scenario whose parameters the SP and the drivers use (a shipped one by name,
    or a file beside this one); its vehicles are not used."""
    set: dict[str, Any] = Field(default_factory=dict)
    """Overrides of its fields (``safety.standstill_gap_m = 6.5``)."""


class OnRamp(_Strict):
    """A single-lane ramp that joins the main road as an acceleration lane on its right:
    the acceleration lane is the SP's slow lane (it ends at the road's ``lane_drop_m``),
    the main road's right lane the SP's fast lane, its left lane outside the SP's two-lane
    model (y = 2 lane widths)."""

    join_m: float = Field(gt=0)
    """Where the ramp meets the main road: the acceleration lane starts here."""
    ramp_length_m: float = Field(gt=20)
    """The ramp before the acceleration lane (it ends at ``join_m``)."""
    acceleration_lane_m: float = Field(ge=50)
    """The acceleration lane's length: it ends at ``join_m`` + this, the road's
    ``lane_drop_m``."""
    speed_limit_mps: float = Field(gt=0, le=70)


class Road(_Strict):
    length_m: float = Field(gt=50, le=20_000)
    lane_width_m: float = Field(gt=2, le=6)
    speed_limit_mps: float = Field(gt=0, le=70)
    lane_drop_m: float | None = Field(default=None, gt=0)
    """Where the slow lane ends (None: both lanes run to the end)."""
    origin_m: float = Field(default=0.0, ge=0)
    """The SUMO position reported as x = 0 (so hand-placed vehicles keep their x)."""
    onramp: OnRamp | None = None
    """An on-ramp: the slow lane is its acceleration lane (None: a straight road)."""

    @model_validator(mode="after")
    def _drop_inside(self) -> Self:
        if self.lane_drop_m is not None and self.lane_drop_m >= self.length_m - 10:
            raise ValueError("lane_drop_m must lie at least 10 m before the road's end")
        ramp = self.onramp
        if ramp is not None:
            if ramp.ramp_length_m > ramp.join_m:
                raise ValueError("the ramp must start on the road: ramp_length_m <= join_m")
            end = ramp.join_m + ramp.acceleration_lane_m
            if self.lane_drop_m is None or abs(self.lane_drop_m - end) > 1e-6:
                raise ValueError(
                    "with an on-ramp, lane_drop_m must be onramp.join_m + "
                    f"onramp.acceleration_lane_m ({end:g} m): the end of the acceleration lane"
                )
        return self


class Sumo(_Strict):
    step_s: float = Field(default=0.1, gt=0, le=1)
    """SUMO's step; it must be the SP's Delta (every step is a sampling time)."""
    duration_s: float = Field(gt=0, le=7200)
    ballistic: bool = True
    """Ballistic position update (exact for constant acceleration over a step)."""
    lanechange_duration_s: float = Field(default=3.0, gt=0, le=10)
    """How long every lane change takes (SUMO's continuous lane change)."""
    time_to_teleport_s: float = Field(default=300.0)
    """SUMO removes a vehicle stuck this long (<= 0: never)."""


class LaneChangeModel(StrEnum):
    LC2013 = "LC2013"
    """SUMO's default lane-change model (Erdmann 2014)."""
    SL2015 = "SL2015"
    """The sublane model: lateral positions on a grid of ``lateral_resolution_m``."""


class LaneChange(_Strict):
    """SUMO's lane-change model for every vehicle of a run, with the parameters that differ
    from SUMO's defaults (None: SUMO's default). The SP's CAVs change lanes only when the
    SP says so, whatever the model."""

    model: LaneChangeModel = LaneChangeModel.LC2013
    cooperative: float | None = Field(default=None, ge=0, le=1)
    """lcCooperative: the willingness to change lanes and to adjust speed (its
    lcCooperativeSpeed follows it) to let another vehicle in; SUMO's default is 1, its
    maximum."""
    assertive: float | None = Field(default=None, gt=0, le=20)
    """lcAssertive: the gap accepted on the target lane is the safe gap divided by this
    (SUMO's default 1)."""
    speed_gain: float | None = Field(default=None, ge=0, le=100)
    """lcSpeedGain: the eagerness to change lanes to drive faster (SUMO's default 1)."""
    strategic: float | None = Field(default=None, ge=0, le=100)
    """lcStrategic: the eagerness to change lanes for the route, here to leave a lane that
    ends (SUMO's default 1; a larger value looks further ahead)."""
    lateral_resolution_m: float | None = Field(default=None, gt=0, le=2)
    """SUMO's --lateral-resolution: the sublane width (SL2015 needs it; it replaces
    ``sumo.lanechange_duration_s``: a change then takes as long as the lateral speed
    allows)."""

    @model_validator(mode="after")
    def _sublanes(self) -> Self:
        sublane = self.model is LaneChangeModel.SL2015
        if sublane != (self.lateral_resolution_m is not None):
            raise ValueError("lateral_resolution_m is SL2015's, and SL2015 needs it")
        return self

    def vtype_attributes(self) -> str:
        """The vType attributes (``laneChangeModel`` and the parameters set)."""
        values = {
            "lcCooperative": self.cooperative,
            "lcAssertive": self.assertive,
            "lcSpeedGain": self.speed_gain,
            "lcStrategic": self.strategic,
        }
        given = "".join(f' {k}="{v:g}"' for k, v in values.items() if v is not None)
        return f' laneChangeModel="{self.model.value}"{given}'


class Baselines(_Strict):
    """The lane changing of the run modes that put SUMO alone against the SP beside
    ``lc2013`` (SUMO's defaults): every vehicle, CAVs and human drivers, drives it."""

    lc2013_tuned: LaneChange | None = None
    """LC2013 with its parameters raised (mode ``lc2013_tuned``; docs/sumo.md says how they
    were chosen)."""
    sl2015: LaneChange | None = None
    """The sublane model (mode ``sl2015``)."""

    @model_validator(mode="after")
    def _models(self) -> Self:
        if self.lc2013_tuned is not None and self.lc2013_tuned.model is not LaneChangeModel.LC2013:
            raise ValueError("lc2013_tuned: model must be LC2013")
        if self.sl2015 is not None and self.sl2015.model is not LaneChangeModel.SL2015:
            raise ValueError("sl2015: model must be SL2015")
        return self


class SpeedMode(StrEnum):
    EXACT = "exact"
    """A vehicle under a reference drives its speed exactly (SUMO's checks off): what the
    bundled simulator does."""
    SAFE = "safe"
    """SUMO's safe speed and acceleration bounds stay on: a vehicle never drives into what
    is ahead of it, whatever its reference says."""


class Bridge(_Strict):
    request_gap_m: float = Field(default=60.0, gt=0)
    """A CAV in the slow lane asks for a lane change when a slow vehicle is ahead of it
    within this distance."""
    period_margin_m: float = Field(default=20.0, ge=0)
    """A CAV asks only when no vehicle within [x_C - L_r - margin, x_U + L_f + margin] in
    the fast lane (the SP's window at t_0, widened) is in another maneuver (the name is
    kept for the scenario files)."""
    toll_tokens: int = Field(default=20, ge=1)
    """Each human driver's toll, committed in its trip as it enters the network."""
    top_up_tokens: int = Field(default=200, ge=1)
    """Each human driver's wallet at entry."""
    speed_mode: SpeedMode = SpeedMode.SAFE
    retry_after_s: float = Field(default=1.0, gt=0)
    """A CAV whose request was refused (or failed) asks again no sooner than this."""
    reports: Literal["all", "near_cavs"] = "all"
    """Who reports each step: every vehicle (as on a road), or only those the SP may need,
    the vehicles within reach of a CAV in the slow lane (its window behind it to L_r plus
    a margin, ahead to the request gap plus L_f plus a margin) and every participant of a
    maneuver under way. ``near_cavs`` is a bench setting: it spares the SP reports no
    maneuver reads."""
    transport: Literal["streams", "relay"] = "streams"
    """How the reports reach the SP: each vehicle over its own stream (as on a road), or
    in one request a step for all of them, each with its vehicle's credential, as a
    roadside unit relays them (``POST /v1/relay/reports``; the CAVs keep their streams
    for their ticks)."""
    lane_end_release_m: float = Field(default=150.0, gt=0)
    """A CAV still in the slow lane this close to the lane drop is handed to SUMO's own
    lane changing (LC2013): a lane change the SP did not complete."""
    lane_end_obstacle: bool = False
    """The end of the slow lane is a standing obstacle the SP knows: a virtual vehicle
    (station type obstacle, SUMO has none) reported at the lane drop, y = 0, at speed 0.
    A CAV in the slow lane with nothing ahead of it up to the lane end asks for a lane
    change with it as U once the end is within ``lane_end_request_m``; a truck within
    ``request_gap_m`` ahead is U as before."""
    lane_end_request_m: float = Field(default=300.0, gt=0)
    one_maneuver_per_vehicle: bool = True
    """A CAV waits while its U or a vehicle in its window takes part in another maneuver
    (False: vehicles take part in several at once, each following its first)."""
    lane_end_behind_leader: bool = False
    """The lane end is U also for a CAV with a car ahead of it in the slow lane (which
    SUMO's car-following keeps it safe from)."""
    advise_humans: bool = False
    """The closing lane's human drivers are advised too: a human driver in the slow lane
    within ``human_request_m`` of the lane end asks, through its own app, for a lane change
    with itself as C (the SP's traffic mode only; docs/sumo.md)."""
    human_request_m: float = Field(default=300.0, gt=0)
    zipper_m: float | None = Field(default=None, gt=0)
    """Merge as a zipper in a queue: farther than this from the lane end, a vehicle that
    may ask does not while the fast lane beside it moves slower than its own lane (than
    U, a truck, or than itself behind the lane end), since the merge would stop it there
    with the slow lane behind it still moving; it asks once the fast lane is as fast, or
    within this distance of the lane end (None: it asks regardless)."""
    keep_distance: bool = False
    """A vehicle under a reference keeps the SP's safe distance d(v) to the vehicle SUMO
    has ahead of it in its lane, where that one is nearer than the predecessor the
    maneuver plans it behind (a vehicle ahead of the SP's window, a truck the planner does
    not plan for, the car ahead of a C whose U is the lane end): a human driver answers
    eq. 19 behind it, a CAV follows its reference where the reference keeps that distance
    (``sim.drivers.FollowReferenceSafely``)."""
    traffic: TrafficBridge = Field(default_factory=lambda: TrafficBridge())
    """What the bridge does differently for the SP's traffic mode (``sp_traffic``)."""

    def for_traffic(self, lane_drop: bool) -> Bridge:
        """These settings with the traffic mode's in force (a road without a lane drop has
        no lane end to be U)."""
        update = self.traffic.model_dump()
        update["lane_end_obstacle"] = update["lane_end_obstacle"] and lane_drop
        return self.model_copy(update=update)


class TrafficBridge(_Strict):
    """The bridge's settings in the SP's traffic mode, replacing those of the same name."""

    lane_end_obstacle: bool = True
    """The lane drop is U on the highway as on the on-ramp (where there is one)."""
    lane_end_request_m: float = Field(default=1000.0, gt=0)
    """A CAV asks this far before the lane end: early, while the fast lane still moves."""
    lane_end_behind_leader: bool = True
    retry_after_s: float = Field(default=0.1, gt=0)
    """A failed request is planned again at once (the next step)."""
    lane_end_release_m: float = Field(default=20.0, gt=0)
    """The SP keeps the merge up to the lane end; LC2013 only as a last resort."""
    one_maneuver_per_vehicle: bool = False
    """Maneuvers near each other share vehicles (the i+1 of one is the i of the next)."""
    advise_humans: bool = True
    """The closing lane's human drivers are advised as C (each asks for itself)."""
    human_request_m: float = Field(default=300.0, gt=0)
    """A human driver asks this far before the lane end (those that LC2013 has not taken
    into the fast lane by then)."""
    keep_distance: bool = False
    """Off: on the congested cell it cut the conflicts of SP-driven followers and cost the
    lane drop discharge (docs/journal/2026-12-25-traffic-conflicts.md); with the fast
    lane's trucks planned around, 1,900 veh/h against 1,987 without it, no gain
    (docs/journal/2026-12-25-traffic-trucks.md)."""
    zipper_m: float | None = Field(default=None, gt=0)
    """Off: measured on the congested cell, no gain (the same journal)."""


class VehicleType(_Strict):
    length_m: float = Field(default=5.0, gt=0)
    min_gap_m: float = Field(default=2.5, ge=0)
    accel_mps2: float = Field(default=3.3, gt=0)
    decel_mps2: float = Field(default=7.0, gt=0)
    sigma: float = Field(default=0.5, ge=0, le=1)
    """Krauss' driver imperfection."""
    tau_s: float = Field(default=1.0, gt=0)
    max_speed_mps: float = Field(default=35.0, gt=0)
    speed_factor: float = Field(default=1.0, gt=0)
    speed_dev: float = Field(default=0.0, ge=0)
    """Spread of the desired speed: SUMO's speedDev (a normal law around speedFactor)."""
    width_m: float = Field(default=1.8, gt=0, le=4)
    """SUMO's vehicle width (its default: 1.8 m a car, 2.4 m a truck); what the matrix's
    leader search reads as the vehicle's lateral extent."""
    emission_class: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.+-]+/[A-Za-z0-9_.+-]+$")
    """SUMO's emission model and class (``HBEFA4/PC_petrol_Euro-4``; None: SUMO's default
    for the vehicle class): fuel and CO2 per vehicle (its emissions device)."""


class Types(_Strict):
    car: VehicleType
    truck: VehicleType
    """The slow vehicles U (station type obstacle)."""


class Distribution(_Strict):
    distribution: Literal["uniform", "beta"]
    low: float = Field(default=0.0, ge=0, le=1)
    high: float = Field(default=1.0, ge=0, le=1)
    a: float = Field(default=2.0, gt=0)
    b: float = Field(default=2.0, gt=0)


class Demand(_Strict):
    flow_veh_per_h: float = Field(ge=1, le=7200)
    """All vehicles entering, over both lanes (a Poisson stream per lane)."""
    cav_share: float = Field(ge=0, le=1)
    """Of the cars (not the trucks)."""
    truck_share: float = Field(ge=0, le=1)
    """Slow vehicles, all in the slow lane (with an on-ramp: of the ramp's vehicles)."""
    slow_lane_share: float = Field(default=0.5, ge=0, le=1)
    """Of the cars, those entering in the slow lane (with an on-ramp: of the main road's
    cars, those entering in its right lane, the SP's fast lane)."""
    ramp_share: float = Field(default=0.0, ge=0, lt=1)
    """With an on-ramp: of all vehicles, those entering from the ramp (a Poisson stream of
    its own); the trucks (``truck_share`` of the ramp's vehicles) enter there only."""
    stubborn_share: float = Field(default=0.0, ge=0, le=1)
    """Of the human drivers, those who react little to the costs (response weights
    ``stubborn_weights``)."""
    stubborn_weights: tuple[float, float] = (0.05, 0.05)
    drivers: int | None = Field(default=None, ge=1, le=100_000)
    """The human drivers are this many people who drive again and again: each human
    vehicle that enters is driven by the driver off the road longest (a new one when all
    are on it), under that driver's id, q_i and response, run after run on one service
    (``sim_client.sumo.drivers``). None: every human vehicle its own driver."""
    drivers_seed: int = 0
    """The draw of those drivers' q_i and responses (the same population whatever the
    run's seed)."""
    q: Distribution
    """The human drivers' compliance proclivity q_i; the SP is told it as its prior."""
    end_s: float = Field(gt=0)
    """Vehicles enter during [0, end_s)."""
    depart_speed_mps: float = Field(default=25.0, gt=0)
    truck_speed_mps: float = Field(default=22.0, gt=0)


class Placed(_Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,40}$")
    kind: Literal["CAV", "HDV", "obstacle"]
    lane: Literal[0, 1]
    x_m: float
    speed_mps: float = Field(gt=0)
    desired_speed_mps: float | None = Field(default=None, gt=0)
    proclivity: float = Field(default=1.0, ge=0, le=1)
    depart_s: float = Field(default=0.0, ge=0)
    response_weights: tuple[float, float] | None = None


class CoScenario(_Strict):
    meta: Meta
    ccc: Ccc = Ccc()
    road: Road
    sumo: Sumo
    bridge: Bridge = Bridge()
    types: Types
    demand: Demand | None = None
    vehicles: list[Placed] = Field(default_factory=list)
    lane_change: LaneChange = LaneChange()
    """The lane changing every vehicle drives outside the SP's references (a baseline mode
    runs with its own from ``baselines``)."""
    baselines: Baselines = Baselines()

    def with_lane_change(self, lane_change: LaneChange) -> CoScenario:
        """The same scenario with every vehicle on ``lane_change``."""
        return self.model_copy(update={"lane_change": lane_change})

    @model_validator(mode="after")
    def _traffic(self) -> Self:
        if self.demand is None and not self.vehicles:
            raise ValueError("a scenario needs a [demand] or [[vehicles]]")
        ids = [v.id for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate vehicle ids")
        for v in self.vehicles:
            if not 0 <= v.x_m + self.road.origin_m < self.road.length_m:
                raise ValueError(f"vehicle {v.id} is not on the road (x_m {v.x_m})")
            if self.road.onramp is not None:
                raise ValueError("an on-ramp scenario takes a [demand], not [[vehicles]]")
            if self.road.lane_drop_m is not None and v.lane == 0:
                if v.x_m + self.road.origin_m >= self.road.lane_drop_m:
                    raise ValueError(f"vehicle {v.id} starts past the end of the slow lane")
        if self.bridge.lane_end_obstacle and self.road.lane_drop_m is None:
            raise ValueError("bridge.lane_end_obstacle needs a road.lane_drop_m")
        if self.road.onramp is not None and (self.demand is None or not self.demand.ramp_share):
            raise ValueError("an on-ramp scenario needs a [demand] with ramp_share > 0")
        if self.road.onramp is None and self.demand is not None and self.demand.ramp_share:
            raise ValueError("demand.ramp_share needs a [road.onramp]")
        return self


def for_traffic(co: CoScenario) -> CoScenario:
    """The scenario as the SP's traffic mode plays it: the bridge's traffic settings."""
    return co.model_copy(update={"bridge": co.bridge.for_traffic(co.road.lane_drop_m is not None)})


def resolve_ccc(co: CoScenario, base_dir: Path | None) -> Scenario:
    """The CCC scenario with the overrides applied, validated like any scenario file."""
    name = co.ccc.scenario
    path = Path(name)
    for folder in (base_dir, SUMO_SCENARIOS):  # beside the file, else beside the shipped ones
        if folder is not None and not path.is_absolute() and (folder / path).exists():
            path = folder / path
            break
    base = load_scenario(scenario_path(path))
    scenario = base.with_values(dict(co.ccc.set), f"{name} with the co-simulation's [ccc.set]")
    if abs(scenario.maneuver.sampling_period_s - co.sumo.step_s) > 1e-9:
        raise ScenarioError(
            f"sumo.step_s ({co.sumo.step_s}) must equal the SP's Delta "
            f"(maneuver.sampling_period_s = {scenario.maneuver.sampling_period_s})"
        )
    return scenario


def co_scenario_path(path_or_name: str | Path) -> Path:
    path = Path(path_or_name)
    shipped = SUMO_SCENARIOS / f"{path.stem}.toml"
    if not path.exists() and path.parent == Path(".") and shipped.exists():
        return shipped
    return path


def shipped_co_scenarios() -> list[str]:
    return sorted(p.stem for p in SUMO_SCENARIOS.glob("*.toml"))


def load_co_scenario(path_or_name: str | Path) -> tuple[CoScenario, Scenario]:
    """The co-simulation scenario and its resolved CCC scenario; errors name the file."""
    path = co_scenario_path(path_or_name)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        shipped = ", ".join(shipped_co_scenarios())
        raise ScenarioError(f"{path}: no such scenario (shipped, by name: {shipped})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    try:
        co = CoScenario.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg'].removeprefix('Value error, ')}"
            for e in exc.errors()
        )
        raise ScenarioError(f"{path}: {problems}") from None
    return co, resolve_ccc(co, path.parent)
