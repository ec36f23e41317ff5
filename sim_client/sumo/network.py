"""The road and its traffic as SUMO files: the network from plain XML by ``netconvert``,
the routes (hand-placed vehicles, or a seeded demand drawn here), SUMO's command line.

The road runs along SUMO's x axis from x = 0, so a position's x coordinate is the
distance along the road. With a lane drop, edge ``up`` has both lanes up to the drop and
edge ``down`` only the fast lane after it (the slow lane has no connection: every vehicle
in it must change lanes before its end).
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
SLOW_LANE, FAST_LANE = 0, 1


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


@dataclass(frozen=True)
class Files:
    net: Path
    routes: Path
    config: Path


def edges(co: CoScenario) -> list[tuple[str, int]]:
    """The route's edges and their lanes."""
    if co.road.lane_drop_m is None:
        return [("road", 2)]
    return [("up", 2), ("down", 1)]


def frame_lane(road_id: str, lane_index: int) -> int:
    """The SP's lane (0 slow, 1 fast) of a SUMO lane: after the drop, and inside the
    junction at the drop, only the fast lane is left."""
    if road_id == "down" or road_id.startswith(":"):
        return FAST_LANE
    return lane_index


def write_network(co: CoScenario, sumo: Sumo, folder: Path) -> Path:
    road = co.road
    nodes = ['<node id="start" x="0" y="0"/>', f'<node id="end" x="{road.length_m}" y="0"/>']
    width, speed = road.lane_width_m, road.speed_limit_mps
    if road.lane_drop_m is None:
        links = [f'<edge id="road" from="start" to="end" numLanes="2" speed="{speed}" '
                 f'width="{width}"/>']  # fmt: skip
        connections: list[str] = []
    else:
        nodes.insert(1, f'<node id="drop" x="{road.lane_drop_m}" y="0"/>')
        links = [
            f'<edge id="up" from="start" to="drop" numLanes="2" speed="{speed}" width="{width}"/>',
            f'<edge id="down" from="drop" to="end" numLanes="1" speed="{speed}" width="{width}"/>',
        ]
        connections = ['<connection from="up" to="down" fromLane="1" toLane="0"/>']
    (folder / "road.nod.xml").write_text(f"<nodes>{''.join(nodes)}</nodes>\n")
    (folder / "road.edg.xml").write_text(f"<edges>{''.join(links)}</edges>\n")
    (folder / "road.con.xml").write_text(f"<connections>{''.join(connections)}</connections>\n")
    net = folder / "road.net.xml"
    command = [
        str(sumo.netconvert_binary), "--node-files", str(folder / "road.nod.xml"),
        "--edge-files", str(folder / "road.edg.xml"),
        "--connection-files", str(folder / "road.con.xml"),
        "--no-turnarounds", "true", "--output-file", str(net), "--no-warnings", "true",
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        last = (done.stderr or done.stdout).strip().splitlines()
        raise SumoUnavailable(f"netconvert failed: {last[-1] if last else done.returncode}")
    return net


def _vtype(type_id: str, t: VehicleType, extra: str = "") -> str:
    return (
        f'<vType id="{type_id}" length="{t.length_m}" minGap="{t.min_gap_m}" '
        f'accel="{t.accel_mps2}" decel="{t.decel_mps2}" sigma="{t.sigma}" tau="{t.tau_s}" '
        f'maxSpeed="{t.max_speed_mps}" speedFactor="{t.speed_factor}" '
        f'speedDev="{t.speed_dev}"{extra}/>'
    )


TYPE_OF = {"CAV": "cav", "HDV": "hdv", "obstacle": "truck"}


def write_routes(co: CoScenario, specs: list[VehicleSpec], folder: Path) -> Path:
    """Every vehicle explicit, in departure order; CAVs drive without Krauss' dawdling."""
    cav = co.types.car.model_copy(update={"sigma": 0.0})
    lines = [
        "<routes>",
        _vtype("hdv", co.types.car),
        _vtype("cav", cav),
        _vtype("truck", co.types.truck, ' vClass="truck" lcSpeedGain="0"'),
        f'<route id="{ROUTE_ID}" edges="{" ".join(e for e, _ in edges(co))}"/>',
    ]
    for s in sorted(specs, key=lambda s: (s.depart_s, s.id)):
        pos = "base" if s.depart_pos_m is None else f"{s.depart_pos_m:.3f}"
        checks = ' insertionChecks="none"' if s.placed else ""
        if not s.placed and s.kind != "obstacle":  # SUMO's desired speed is the SP's
            checks += f' speedFactor="{s.desired_speed_mps / co.road.speed_limit_mps:.4f}"'
        lines.append(
            f'<vehicle id={quoteattr(s.id)} type="{TYPE_OF[s.kind]}" route="{ROUTE_ID}" '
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
        )  # fmt: skip
        for v in co.vehicles
    ]


def draw_q(rng: np.random.Generator, q: Distribution) -> float:
    if q.distribution == "uniform":
        return float(rng.uniform(q.low, q.high))
    return float(q.low + (q.high - q.low) * rng.beta(q.a, q.b))


def demand_specs(co: CoScenario) -> list[VehicleSpec]:
    """The seeded demand: Poisson arrivals at flow_veh_per_h over [0, end_s), each a
    truck (slow lane) or a car (CAV or human, in either lane), a human's q drawn from
    the stated distribution; the same seed gives the same vehicles."""
    d = co.demand
    if d is None:
        return []
    rng = np.random.default_rng(co.meta.seed)
    specs: list[VehicleSpec] = []
    t, n = 0.0, 0
    rate_per_s = d.flow_veh_per_h / 3600.0
    limit = co.types.car.max_speed_mps
    while True:
        t += float(rng.exponential(1.0 / rate_per_s))
        depart = round(t, 1)
        if depart >= d.end_s:
            break
        n += 1
        if rng.random() < d.truck_share:
            speed = min(d.truck_speed_mps, co.types.truck.max_speed_mps)
            specs.append(VehicleSpec(f"truck.{n}", "obstacle", depart, 0, None, speed, speed))
            continue
        lane = SLOW_LANE if rng.random() < d.slow_lane_share else FAST_LANE
        factor = max(0.8, float(rng.normal(co.types.car.speed_factor, 0.05)))
        desired = min(co.road.speed_limit_mps * factor, limit)
        if rng.random() < d.cav_share:
            specs.append(VehicleSpec(f"cav.{n}", "CAV", depart, lane, None,
                                     d.depart_speed_mps, desired))  # fmt: skip
            continue
        q = draw_q(rng, d.q)
        weights = d.stubborn_weights if rng.random() < d.stubborn_share else None
        specs.append(VehicleSpec(f"hdv.{n}", "HDV", depart, lane, None, d.depart_speed_mps,
                                 desired, q, weights))  # fmt: skip
    return specs


def sumo_command(co: CoScenario, sumo: Sumo, files: Files, folder: Path) -> list[str]:
    """SUMO's command line (also written as ``run.sumocfg`` for sumo-gui)."""
    s = co.sumo
    return [
        str(sumo.sumo_binary), "-n", str(files.net), "-r", str(files.routes),
        "--begin", "0", "--end", f"{s.duration_s}", "--step-length", f"{s.step_s}",
        "--step-method.ballistic", str(s.ballistic).lower(),
        "--lanechange.duration", f"{s.lanechange_duration_s}",
        "--seed", str(co.meta.seed), "--time-to-teleport", f"{s.time_to_teleport_s}",
        "--collision.action", "warn", "--collision.mingap-factor", "0",
        "--collision.check-junctions", "true",
        "--tripinfo-output", str(folder / "tripinfo.xml"),
        "--statistic-output", str(folder / "statistics.xml"),
        "--no-step-log", "true", "--no-warnings", "true", "--log", str(folder / "sumo.log"),
    ]  # fmt: skip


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
