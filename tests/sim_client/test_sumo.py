"""The SUMO co-simulation: scenarios, the seeded demand, a missing SUMO, and runs of SUMO
against a real (embedded) service: the paper's platoon takes the bundled simulator's
decisions, a run that ends mid-maneuver settles its toll, the highway with its lane drop
and the on-ramp merge run collision-free from the command line."""

from __future__ import annotations

import csv
import json
import math
import xml.etree.ElementTree as ElementTree
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from sim.closed_loop import run_closed_loop
from sim.scenario import ScenarioError
from sim_client.cli import cli
from sim_client.runner import Service
from sim_client.sumo import install
from sim_client.sumo.network import demand_specs
from sim_client.sumo.run import RunMode, co_service, run_modes
from sim_client.sumo.scenario import (
    CoScenario,
    load_co_scenario,
    resolve_ccc,
    shipped_co_scenarios,
)
from tests.sim_client.test_view import sumo_replay_checks

SUMO_MISSING: str | None
try:
    install.find_sumo()
    SUMO_MISSING = None
except install.SumoUnavailable as exc:
    SUMO_MISSING = str(exc)
needs_sumo = pytest.mark.skipif(SUMO_MISSING is not None, reason=str(SUMO_MISSING))


# -- scenarios and demand (no SUMO) ---------------------------------------------------------


def test_the_shipped_scenarios_load_with_every_value_stated() -> None:
    assert {"paper", "highway", "onramp"} <= set(shipped_co_scenarios())
    co, ccc = load_co_scenario("highway")
    assert co.road.lane_drop_m == 1800.0
    assert co.demand is not None and 1200 <= co.demand.flow_veh_per_h <= 3600
    assert 0.1 <= co.demand.cav_share <= 0.5
    assert ccc.safety.standstill_gap_m == pytest.approx(1.5 + co.types.car.length_m)
    paper, paper_ccc = load_co_scenario("paper")
    assert [v.id for v in paper.vehicles] == [v.id for v in paper_ccc.vehicles]
    for placed in paper.vehicles:  # the same platoon as sim/scenarios/paper.toml
        v = paper_ccc.vehicle(placed.id)
        assert (placed.x_m, placed.speed_mps) == (v.x_m, v.speed_mps)
        assert placed.lane == (1 if v.y_m > 0 else 0)


def _with(co: CoScenario, section: str, **values: object) -> dict[str, object]:
    data = co.model_dump()
    data[section] = {**data[section], **values}
    return data


@pytest.mark.parametrize(
    ("section", "values", "message"),
    [
        ("road", {"lane_drop_m": 1995.0}, "lane_drop_m must lie at least 10 m"),
        ("sumo", {"step_s": 0.2}, "must equal the SP's Delta"),
        ("demand", {"cav_share": 1.5}, "less than or equal to 1"),
    ],
)
def test_bad_scenarios_are_refused_naming_the_field(
    tmp_path: Path, section: str, values: dict[str, object], message: str
) -> None:
    co, _ = load_co_scenario("highway")
    data = _with(co, section, **values)
    with pytest.raises((ScenarioError, ValueError), match=message):
        resolve_ccc(CoScenario.model_validate(data), None)


def test_an_unknown_scenario_names_the_shipped_ones() -> None:
    with pytest.raises(ScenarioError, match="shipped, by name: .*highway"):
        load_co_scenario("no-such-scenario")


def test_the_demand_is_seeded_and_follows_its_shares() -> None:
    co, _ = load_co_scenario("highway")
    first, again = demand_specs(co), demand_specs(co)
    assert first == again
    other = demand_specs(co.model_copy(update={"meta": co.meta.model_copy(update={"seed": 8})}))
    assert other != first
    assert co.demand is not None
    cars = [s for s in first if s.kind != "obstacle"]
    humans = [s for s in cars if s.kind == "HDV"]
    # Poisson arrivals: the count within 4 standard deviations of its mean
    mean = co.demand.flow_veh_per_h * co.demand.end_s / 3600
    assert abs(len(first) - mean) < 4 * math.sqrt(mean)
    assert 0.15 < sum(s.kind == "CAV" for s in cars) / len(cars) < 0.45
    assert all(0.0 <= s.proclivity <= 1.0 for s in humans)
    assert all(s.lane == 0 for s in first if s.kind == "obstacle")
    assert all(s.depart_s < co.demand.end_s for s in first)


def test_the_onramp_demand_enters_from_the_main_road_and_the_ramp() -> None:
    co, _ = load_co_scenario("onramp")
    ramp, d = co.road.onramp, co.demand
    assert ramp is not None and d is not None and co.bridge.lane_end_obstacle
    assert co.road.lane_drop_m == ramp.join_m + ramp.acceleration_lane_m
    specs = demand_specs(co)
    assert specs == demand_specs(co)
    from_ramp = [s for s in specs if s.route == "ramp"]
    main = [s for s in specs if s.route == "main"]
    for stream, flow in ((from_ramp, d.ramp_share), (main, 1 - d.ramp_share)):
        mean = d.flow_veh_per_h * flow * d.end_s / 3600  # Poisson: within 4 sigma
        assert abs(len(stream) - mean) < 4 * math.sqrt(mean)
    assert all(s.lane == 0 for s in from_ramp) and {s.lane for s in main} == {0, 1}
    assert all(s.kind != "obstacle" for s in main)  # the trucks enter from the ramp only
    assert any(s.kind == "CAV" for s in from_ramp)
    assert len({s.id for s in specs}) == len(specs)


def test_an_onramp_needs_its_lane_drop_at_the_acceleration_lanes_end() -> None:
    co, _ = load_co_scenario("onramp")
    with pytest.raises(ValueError, match="lane_drop_m must be onramp.join_m"):
        CoScenario.model_validate(_with(co, "road", lane_drop_m=1000.0))


def test_a_missing_sumo_is_one_line_and_exit_1(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(install, "shutil", SimpleNamespace(which=lambda name: None))
    monkeypatch.setattr(install, "importlib", SimpleNamespace(import_module=_no_module))
    monkeypatch.delenv("SUMO_HOME", raising=False)
    with pytest.raises(install.SumoUnavailable, match=r"pip install -e '\.\[sumo\]'"):
        install.find_sumo()
    result = CliRunner().invoke(cli, ["sim", "sumo", "paper", "--out", "unused"])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "SUMO's sumo binary was not found" in lines[0], result.output


def test_an_unknown_transport_is_one_line_and_exit_1(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli, ["sim", "sumo", "paper", "--transport", "pigeon", "--out", str(tmp_path / "x")]
    )
    assert result.exit_code == 1
    assert "--transport 'pigeon': streams or relay" in result.output
    assert not (tmp_path / "x").exists()


def _no_module(name: str) -> object:
    raise ImportError(f"No module named {name!r}")


# -- SUMO against the service ---------------------------------------------------------------


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    _, ccc = load_co_scenario("paper")
    with co_service(ccc, tmp_path_factory.mktemp("sp"), None, None) as s:
        yield s


@pytest.mark.slow
@needs_sumo
@pytest.mark.parametrize("transport", ["streams", "relay"])
def test_the_paper_platoon_on_sumo_takes_the_bundled_simulators_decisions(
    service: Service, tmp_path: Path, transport: str
) -> None:
    """Whether each vehicle reports over its stream or a relay sends them all at once."""
    co, ccc = load_co_scenario("paper")
    co = co.model_copy(update={"bridge": co.bridge.model_copy(update={"transport": transport})})
    bundled = run_closed_loop(ccc).summary()
    (run,) = run_modes(co, ccc, tmp_path, [RunMode.SP], service)
    assert run.summary["reports"] > 0 and run.summary["reports_refused"] == 0
    (maneuver,) = run.log.maneuvers
    assert maneuver.outcome == "completed", maneuver.detail
    assert maneuver.pair() == bundled["merging_pair"]
    t_lateral = maneuver.t_lateral_s()
    assert t_lateral is not None
    assert abs(t_lateral - bundled["t_lateral_s"]) <= ccc.maneuver.sampling_period_s + 1e-9
    assert sorted(maneuver.participants) == sorted(v.id for v in ccc.vehicles)
    assert run.summary["collisions"] == 0
    assert run.summary["ledger_verified"] is True
    tokens = run.summary["tokens"]["human"]
    assert tokens["committed"] == 2 * co.bridge.toll_tokens
    assert tokens["forfeited"] + tokens["refunded"] == tokens["committed"]
    # a period is a trip: each human driver assessed in the one it opened as it entered
    sp_id = {v: f"{p.split('.', 1)[0]}.{v}" for p in [maneuver.id] for v in maneuver.participants}
    trips = service.auditor.maneuver(maneuver.id).trips
    humans = [v.id for v in ccc.vehicles if v.kind == "HDV"]
    assert trips == {sp_id[h]: f"{sp_id[h]}.trip" for h in humans}
    for trip in trips.values():
        rows = service.auditor.period_assessments(trip).items
        assert rows and {a.maneuver_id for a in rows} == {maneuver.id}
        assert service.auditor.period(trip).status == "closed"


@pytest.mark.slow
@needs_sumo
def test_a_run_ending_mid_maneuver_aborts_it_and_settles_the_tolls(
    service: Service, tmp_path: Path
) -> None:
    co, ccc = load_co_scenario("paper")
    short = co.model_copy(update={"sumo": co.sumo.model_copy(update={"duration_s": 1.0})})
    (run,) = run_modes(short, ccc, tmp_path, [RunMode.SP], service)
    (maneuver,) = run.log.maneuvers
    assert maneuver.outcome == "aborted" and maneuver.detail == "the run ended"
    tokens = run.summary["tokens"]["human"]
    assert tokens["forfeited"] + tokens["refunded"] == tokens["committed"] == 40
    assert run.summary["ledger_verified"] is True


@pytest.mark.slow
@needs_sumo
def test_the_highway_runs_from_the_command_line_without_collisions(tmp_path: Path) -> None:
    out = tmp_path / "highway"
    result = CliRunner().invoke(
        cli,
        [
            "sim",
            "sumo",
            "highway",
            "--duration",
            "60",
            "--modes",
            "sp,sp_traffic,lc2013",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    sp, alone = summary["modes"]["sp"], summary["modes"]["lc2013"]
    _, ccc = load_co_scenario("highway")
    initial = ccc.compliance.global_cost_initial
    for mode in ("sp", "sp_traffic"):  # C(k) per region: each SP mode from the initial C
        with (out / mode / "regions.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert rows and {r["region_id"] for r in rows} == {"default"}
        assert float(rows[0]["cost_before"]) == initial  # no other mode's C carried in
        for before, after in zip(rows, rows[1:], strict=False):
            assert float(after["cost_before"]) == float(before["cost_after"])
        assert summary["modes"][mode]["regions"]["default"]["instants"] == len(rows)
    assert "regions" not in alone or alone["regions"] == {}
    assert sp["collisions"] == 0 and sp["ledger_verified"] is True
    assert sum(sp["maneuvers"].values()) >= 1
    assert sp["reports"] > 0 and alone["reports"] == 0
    for name in (
        "table.md",
        "over_time.png",
        "regions.png",
        "sp/trajectories.csv",
        "sp/time_space.png",
        "sp/maneuvers.csv",
        "lc2013/tripinfo.xml",
        "provenance.json",
    ):
        assert (out / name).is_file(), name
    header = (out / "sp" / "trajectories.csv").read_text().splitlines()[0]
    assert header == "t_s,vehicle,kind,x_m,y_m,lane,speed_mps,accel_mps2"
    with (out / "sp" / "maneuvers.csv").open() as f:
        logged = {m["maneuver"] for m in csv.DictReader(f) if int(m["ticks"])}
    sumo_replay_checks(out / "sp", logged)  # `ccc view` plays it
    sumo_replay_checks(out / "lc2013", set())


@pytest.mark.slow
@needs_sumo
def test_the_onramp_merges_from_the_acceleration_lane_without_collisions(
    tmp_path: Path,
) -> None:
    out = tmp_path / "onramp"
    result = CliRunner().invoke(
        cli,
        [
            "sim",
            "sumo",
            "onramp",
            "--duration",
            "60",
            "--modes",
            "sp,lc2013",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    co, _ = load_co_scenario("onramp")
    assert co.road.onramp is not None and co.road.lane_drop_m is not None
    # the network: the ramp, then the acceleration lane (lane 0 of acc) that leads nowhere
    net = ElementTree.parse(out / "sp" / "road.net.xml").getroot()
    lanes = {lane.get("id"): lane for lane in net.iter("lane")}
    assert {"ramp_0", "acc_0", "acc_1", "acc_2", "up_0", "up_1", "down_0", "down_1"} <= set(lanes)
    acc_0 = float(lanes["acc_0"].get("length") or 0)
    assert abs(acc_0 - co.road.onramp.acceleration_lane_m) < 10  # less the junctions
    links = {(c.get("from"), c.get("fromLane"), c.get("to")) for c in net.iter("connection")}
    assert ("ramp", "0", "acc") in links and ("acc", "1", "down") in links
    assert not any(f == "acc" and lane == "0" for f, lane, _ in links)
    # vehicles enter from both; the lane end is the SP's, not SUMO's
    with (out / "sp" / "trajectories.csv").open() as f:
        rows = list(csv.DictReader(f))
    seen = {r["vehicle"] for r in rows}
    assert any(v.startswith("ramp.") for v in seen) and any(not v.startswith("ramp.") for v in seen)
    assert "lane_end" not in seen
    drop = co.road.lane_drop_m - co.road.origin_m
    assert all(float(r["x_m"]) < drop for r in rows if r["lane"] == "0")  # nobody past it
    # the CAVs from the ramp ask with the lane end as U; a completed merge ends in lane 1
    with (out / "sp" / "maneuvers.csv").open() as f:
        maneuvers = list(csv.DictReader(f))
    assert maneuvers and all(m["cav"].startswith("ramp.cav.") for m in maneuvers)
    assert all("lane_end" in m["participants"].split() for m in maneuvers)
    assert all(m["outcome"] in {"completed", "failed", "refused", "aborted"} for m in maneuvers)
    completed = [m["cav"] for m in maneuvers if m["outcome"] == "completed"]
    assert completed
    for cav in completed:
        last = [r for r in rows if r["vehicle"] == cav][-1]
        assert last["lane"] == "1", cav
    summary = json.loads((out / "summary.json").read_text())
    sp, alone = summary["modes"]["sp"], summary["modes"]["lc2013"]
    assert sp["collisions"] == 0 and sp["ledger_verified"] is True
    assert sp["lane_changes_completed"] == len(completed)
    road = json.loads((out / "sp" / "live.jsonl").read_text().splitlines()[0])
    assert [f["kind"] for f in road["features"]] == ["on_ramp"]  # what the page draws
    assert alone["lane_changes_completed"] == 0 and alone["cav_lane_changes"] >= 1
