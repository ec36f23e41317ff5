"""The road and its traffic as SUMO files: the network from plain XML by ``netconvert``,
the routes (hand-placed vehicles, or a seeded demand drawn here), SUMO's command line.

The road runs along SUMO's x axis from x = 0, so a position's x coordinate is the
distance along the road. With a lane drop, edge ``up`` has both lanes up to the drop and
edge ``down`` only the fast lane after it (the slow lane has no connection: every vehicle
in it must change lanes before its end).

With an on-ramp, the main road has two lanes throughout (``up`` to the join, ``acc``
along the acceleration lane, ``down`` after it) and the ramp (edge ``ramp``, one lane)
becomes the acceleration lane: SUMO lane 0 of ``acc``, which has no connection beyond the
lane drop. The SP's two lanes are the acceleration lane (slow, with the ramp before it)
and the main road's right lane (fast: SUMO lane 1 of ``acc``, lane 0 of ``up`` and
``down``); the main road's left lane is SP lane 2 (y = 2 lane widths), outside the SP's
model. Lanes share their left border (SUMO's default ``spreadType``), so the main road's
lanes stay straight through both junctions; the ramp comes in at an angle over its first
half and runs beside the main road over its second, in line with the acceleration lane.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Literal
from xml.sax.saxutils import quoteattr

import numpy as np

from sim_client.sumo.install import Sumo, SumoUnavailable
from sim_client.sumo.scenario import CoScenario, Distribution, VehicleType

ROUTE_ID = "main"
RAMP_ROUTE_ID = "ramp"
SLOW_LANE, FAST_LANE = 0, 1
LANE_END_ID = "lane_end"
"""The virtual obstacle at the end of the slow lane (``bridge.lane_end_obstacle``)."""
RAMP_OFFSET_M = 30.0
"""How far to the side of the main road the ramp starts (its first half is angled)."""


@dataclass(frozen=True)
class VehicleSpec:
    """What the bridge knows of a vehicle before it enters: its class and its driver."""

    id: str
    kind: Literal["CAV", "HDV", "obstacle"]
    """The SP's station type."""
    depart_s: float
    lane: int
    depart_pos_m: float | None
    depart_speed_mps: float
    desired_speed_mps: float
    proclivity: float = 1.0
    response_weights: tuple[float, float] | None = None
    placed: bool = False
    """Hand-placed (inserted where it is told, whatever the gaps)."""
    route: str = ROUTE_ID
    """``main`` (the main road from its start) or ``ramp`` (from the on-ramp); ``lane`` is
    the SUMO lane of the route's first edge."""


@dataclass(frozen=True)
class Files:
    net: Path
    routes: Path
    config: Path


def edges(co: CoScenario) -> list[tuple[str, int]]:
    """The main route's edges and their lanes."""
    if co.road.onramp is not None:
        return [("up", 2), ("acc", 3), ("down", 2)]
    if co.road.lane_drop_m is None:
        return [("road", 2)]
    return [("up", 2), ("down", 1)]


def route_edges(co: CoScenario) -> dict[str, list[str]]:
    main = [e for e, _ in edges(co)]
    if co.road.onramp is None:
        return {ROUTE_ID: main}
    return {ROUTE_ID: main, RAMP_ROUTE_ID: ["ramp", "acc", "down"]}


def frame_lane(road_id: str, lane_index: int, onramp: bool = False) -> int:
    """The SP's lane (0 slow, 1 fast) of a SUMO lane: after the drop, and inside the
    junction at the drop, only the fast lane is left. With an on-ramp: the ramp and the
    acceleration lane are the slow lane, the main road's lanes 1 (right) and 2 (left);
    a lane inside a junction is the lane it leads to (``Traffic`` looks it up)."""
    if not onramp:
        if road_id == "down" or road_id.startswith(":"):
            return FAST_LANE
        return lane_index
    if road_id == "ramp":
        return SLOW_LANE
    if road_id == "acc":
        return lane_index
    return lane_index + 1


def may_merge(road_id: str, onramp: bool) -> bool:
    """Whether a vehicle in the slow lane here has the fast lane beside it (on the ramp it
    has not: it joins the road at the acceleration lane)."""
    return not onramp or road_id == "acc"


def write_network(co: CoScenario, sumo: Sumo, folder: Path) -> Path:
    road = co.road
    nodes = ['<node id="start" x="0" y="0"/>', f'<node id="end" x="{road.length_m}" y="0"/>']
    width, speed = road.lane_width_m, road.speed_limit_mps
    if road.lane_drop_m is None:
        links = [
            f'<edge id="road" from="start" to="end" numLanes="2" speed="{speed}" width="{width}"/>'
        ]
        connections: list[str] = []
    else:
        nodes.insert(1, f'<node id="drop" x="{road.lane_drop_m}" y="0"/>')
        links = [
            f'<edge id="up" from="start" to="drop" numLanes="2" speed="{speed}" width="{width}"/>',
            f'<edge id="down" from="drop" to="end" numLanes="1" speed="{speed}" width="{width}"/>',
        ]
        connections = ['<connection from="up" to="down" fromLane="1" toLane="0"/>']
    if road.onramp is not None:
        nodes, links, connections = _onramp(co)
    (folder / "road.nod.xml").write_text(f"<nodes>{''.join(nodes)}</nodes>\n")
    (folder / "road.edg.xml").write_text(f"<edges>{''.join(links)}</edges>\n")
    (folder / "road.con.xml").write_text(f"<connections>{''.join(connections)}</connections>\n")
    net = folder / "road.net.xml"
    command = [
        str(sumo.netconvert_binary),
        "--node-files",
        str(folder / "road.nod.xml"),
        "--edge-files",
        str(folder / "road.edg.xml"),
        "--connection-files",
        str(folder / "road.con.xml"),
        "--no-turnarounds",
        "true",
        "--output-file",
        str(net),
        "--no-warnings",
        "true",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        last = (done.stderr or done.stdout).strip().splitlines()
        raise SumoUnavailable(f"netconvert failed: {last[-1] if last else done.returncode}")
    return net


def _onramp(co: CoScenario) -> tuple[list[str], list[str], list[str]]:
    """The main road's nodes and edges, the ramp and the acceleration lane (see the
    module's docstring)."""
    road, ramp = co.road, co.road.onramp
    assert ramp is not None and road.lane_drop_m is not None
    width, speed = road.lane_width_m, road.speed_limit_mps
    start_x, edge_y = ramp.join_m - ramp.ramp_length_m, -2 * width  # the ramp's left border
    half_x = ramp.join_m - ramp.ramp_length_m / 2
    nodes = [
        '<node id="start" x="0" y="0"/>',
        f'<node id="join" x="{ramp.join_m}" y="0"/>',
        f'<node id="drop" x="{road.lane_drop_m}" y="0"/>',
        f'<node id="end" x="{road.length_m}" y="0"/>',
        f'<node id="ramp_start" x="{start_x}" y="{edge_y - RAMP_OFFSET_M}"/>',
    ]
    attributes = f'speed="{speed}" width="{width}"'
    links = [
        f'<edge id="up" from="start" to="join" numLanes="2" {attributes}/>',
        f'<edge id="acc" from="join" to="drop" numLanes="3" {attributes}/>',
        f'<edge id="down" from="drop" to="end" numLanes="2" {attributes}/>',
        f'<edge id="ramp" from="ramp_start" to="join" numLanes="1" '
        f'speed="{ramp.speed_limit_mps}" width="{width}" shape="{start_x},'
        f'{edge_y - RAMP_OFFSET_M} {half_x},{edge_y} {ramp.join_m},{edge_y}"/>',
    ]
    connections = [
        '<connection from="up" to="acc" fromLane="0" toLane="1"/>',
        '<connection from="up" to="acc" fromLane="1" toLane="2"/>',
        '<connection from="ramp" to="acc" fromLane="0" toLane="0"/>',
        '<connection from="acc" to="down" fromLane="1" toLane="0"/>',
        '<connection from="acc" to="down" fromLane="2" toLane="1"/>',
    ]
    return nodes, links, connections


def _vtype(type_id: str, t: VehicleType, extra: str = "") -> str:
    if t.emission_class is not None:
        extra = f' emissionClass="{t.emission_class}"{extra}'
    return (
        f'<vType id="{type_id}" length="{t.length_m}" width="{t.width_m}" minGap="{t.min_gap_m}" '
        f'accel="{t.accel_mps2}" decel="{t.decel_mps2}" sigma="{t.sigma}" tau="{t.tau_s}" '
        f'maxSpeed="{t.max_speed_mps}" speedFactor="{t.speed_factor}" '
        f'speedDev="{t.speed_dev}"{extra}/>'
    )


TYPE_OF = {"CAV": "cav", "HDV": "hdv", "obstacle": "truck"}


def write_routes(co: CoScenario, specs: list[VehicleSpec], folder: Path) -> Path:
    """Every vehicle explicit, in departure order; CAVs drive without Krauss' dawdling."""
    cav = co.types.car.model_copy(update={"sigma": 0.0})
    lane_change = co.lane_change.vtype_attributes()
    truck = co.lane_change.model_copy(update={"speed_gain": 0.0}).vtype_attributes()
    lines = [
        "<routes>",
        _vtype("hdv", co.types.car, lane_change),
        _vtype("cav", cav, lane_change),
        _vtype("truck", co.types.truck, f' vClass="truck"{truck}'),  # trucks never overtake
        *(f'<route id="{r}" edges="{" ".join(e)}"/>' for r, e in route_edges(co).items()),
    ]
    for s in sorted(specs, key=lambda s: (s.depart_s, s.id)):
        pos = "base" if s.depart_pos_m is None else f"{s.depart_pos_m:.3f}"
        checks = ' insertionChecks="none"' if s.placed else ""
        if not s.placed and s.kind != "obstacle":  # SUMO's desired speed is the SP's
            checks += f' speedFactor="{s.desired_speed_mps / co.road.speed_limit_mps:.4f}"'
        lines.append(
            f'<vehicle id={quoteattr(s.id)} type="{TYPE_OF[s.kind]}" route="{s.route}" '
            f'depart="{s.depart_s:.1f}" departLane="{s.lane}" departPos="{pos}" '
            f'departSpeed="{s.depart_speed_mps:.3f}"{checks}/>'
        )
    lines.append("</routes>")
    routes = folder / "routes.rou.xml"
    routes.write_text("\n".join(lines) + "\n")
    return routes


def placed_specs(co: CoScenario) -> list[VehicleSpec]:
    return [
        VehicleSpec(
            v.id,
            v.kind,
            v.depart_s,
            v.lane,
            v.x_m + co.road.origin_m,
            v.speed_mps,
            v.desired_speed_mps or v.speed_mps,
            v.proclivity,
            v.response_weights,
            placed=True,
        )
        for v in co.vehicles
    ]


def draw_q(rng: np.random.Generator, q: Distribution) -> float:
    if q.distribution == "uniform":
        return float(rng.uniform(q.low, q.high))
    return float(q.low + (q.high - q.low) * rng.beta(q.a, q.b))


def demand_specs(co: CoScenario) -> list[VehicleSpec]:
    """The seeded demand: Poisson arrivals at flow_veh_per_h over [0, end_s), each a
    truck (slow lane) or a car (CAV or human, in either lane), a human's q drawn from
    the stated distribution; the same seed gives the same vehicles. With an on-ramp, the
    main road's stream (cars only, ``1 - ramp_share`` of the flow) is drawn first, then
    the ramp's (``ramp_share``, ``truck_share`` of it trucks), from the same generator."""
    d = co.demand
    if d is None:
        return []
    rng = np.random.default_rng(co.meta.seed)
    if co.road.onramp is None:
        return _stream(co, rng, d.flow_veh_per_h, d.truck_share, ROUTE_ID, "")
    main = _stream(co, rng, d.flow_veh_per_h * (1 - d.ramp_share), 0.0, ROUTE_ID, "")
    ramp = _stream(co, rng, d.flow_veh_per_h * d.ramp_share, d.truck_share, RAMP_ROUTE_ID, "ramp.")
    return main + ramp


def _stream(
    co: CoScenario,
    rng: np.random.Generator,
    flow_veh_per_h: float,
    truck_share: float,
    route: str,
    prefix: str,
) -> list[VehicleSpec]:
    d = co.demand
    assert d is not None
    specs: list[VehicleSpec] = []
    t, n = 0.0, 0
    rate_per_s = flow_veh_per_h / 3600.0
    limit = co.types.car.max_speed_mps
    ramp = route == RAMP_ROUTE_ID and co.road.onramp is not None
    depart_speed = d.depart_speed_mps
    if ramp:
        assert co.road.onramp is not None
        depart_speed = min(depart_speed, co.road.onramp.speed_limit_mps)
    while True:
        t += float(rng.exponential(1.0 / rate_per_s))
        depart = round(t, 1)
        if depart >= d.end_s:
            break
        n += 1
        if rng.random() < truck_share:
            speed = min(d.truck_speed_mps, co.types.truck.max_speed_mps)
            speed = min(speed, depart_speed) if ramp else speed
            specs.append(
                VehicleSpec(
                    f"{prefix}truck.{n}", "obstacle", depart, 0, None, speed, speed, route=route
                )
            )
            continue
        lane = SLOW_LANE if rng.random() < d.slow_lane_share else FAST_LANE
        lane = SLOW_LANE if ramp else lane
        factor = max(0.8, float(rng.normal(co.types.car.speed_factor, 0.05)))
        desired = min(co.road.speed_limit_mps * factor, limit)
        if rng.random() < d.cav_share:
            specs.append(
                VehicleSpec(
                    f"{prefix}cav.{n}",
                    "CAV",
                    depart,
                    lane,
                    None,
                    depart_speed,
                    desired,
                    route=route,
                )
            )
            continue
        q = draw_q(rng, d.q)
        weights = d.stubborn_weights if rng.random() < d.stubborn_share else None
        specs.append(
            VehicleSpec(
                f"{prefix}hdv.{n}",
                "HDV",
                depart,
                lane,
                None,
                depart_speed,
                desired,
                q,
                weights,
                route=route,
            )
        )
    return specs


def sumo_command(co: CoScenario, sumo: Sumo, files: Files, folder: Path) -> list[str]:
    """SUMO's command line (also written as ``run.sumocfg`` for sumo-gui): every vehicle
    with SUMO's emissions device (its fuel and CO2 in ``tripinfo.xml``)."""
    s, sublanes = co.sumo, co.lane_change.lateral_resolution_m
    lateral = (
        ["--lanechange.duration", f"{s.lanechange_duration_s}"]
        if sublanes is None
        else ["--lateral-resolution", f"{sublanes}"]
    )
    return [
        str(sumo.sumo_binary),
        "-n",
        str(files.net),
        "-r",
        str(files.routes),
        "--begin",
        "0",
        "--end",
        f"{s.duration_s}",
        "--step-length",
        f"{s.step_s}",
        "--step-method.ballistic",
        str(s.ballistic).lower(),
        *lateral,
        "--device.emissions.probability",
        "1",
        "--seed",
        str(co.meta.seed),
        "--time-to-teleport",
        f"{s.time_to_teleport_s}",
        "--collision.action",
        "warn",
        "--collision.mingap-factor",
        "0",
        "--collision.check-junctions",
        "true",
        "--tripinfo-output",
        str(folder / "tripinfo.xml"),
        "--statistic-output",
        str(folder / "statistics.xml"),
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--log",
        str(folder / "sumo.log"),
    ]


def write_files(co: CoScenario, sumo: Sumo, specs: list[VehicleSpec], folder: Path) -> Files:
    folder.mkdir(parents=True, exist_ok=True)
    net = write_network(co, sumo, folder)
    routes = write_routes(co, specs, folder)
    config = folder / "run.sumocfg"
    config.write_text(
        "<configuration><input>"
        f'<net-file value="{net.name}"/><route-files value="{routes.name}"/>'
        f'</input><time><begin value="0"/><end value="{co.sumo.duration_s}"/>'
        f'<step-length value="{co.sumo.step_s}"/></time></configuration>\n'
    )
    return Files(net, routes, config)
