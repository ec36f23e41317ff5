"""The SUMO co-simulation: scenarios, the seeded demand, a missing SUMO, and runs of SUMO
against a real (embedded) service: the paper's platoon takes the bundled simulator's
decisions, a run that ends mid-maneuver settles its toll, the highway with its lane drop
runs collision-free from the command line."""

from __future__ import annotations

import json
import math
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

SUMO_MISSING: str | None
try:
    install.find_sumo()
    SUMO_MISSING = None
except install.SumoUnavailable as exc:
    SUMO_MISSING = str(exc)
needs_sumo = pytest.mark.skipif(SUMO_MISSING is not None, reason=str(SUMO_MISSING))


# -- scenarios and demand (no SUMO) ---------------------------------------------------------


def test_the_shipped_scenarios_load_with_every_value_stated() -> None:
    assert {"paper", "highway"} <= set(shipped_co_scenarios())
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
def test_the_paper_platoon_on_sumo_takes_the_bundled_simulators_decisions(
    service: Service, tmp_path: Path
) -> None:
    co, ccc = load_co_scenario("paper")
    bundled = run_closed_loop(ccc).summary()
    (run,) = run_modes(co, ccc, tmp_path, [RunMode.SP], service)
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
            "sp,lc2013",
            "--out",
            str(out),
        ],  # fmt: skip
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    sp, alone = summary["modes"]["sp"], summary["modes"]["lc2013"]
    assert sp["collisions"] == 0 and sp["ledger_verified"] is True
    assert sum(sp["maneuvers"].values()) >= 1
    assert sp["reports"] > 0 and alone["reports"] == 0
    for name in ("table.md", "over_time.png", "sp/trajectories.csv", "sp/time_space.png",
                 "sp/maneuvers.csv", "lc2013/tripinfo.xml", "provenance.json"):  # fmt: skip
        assert (out / name).is_file(), name
    header = (out / "sp" / "trajectories.csv").read_text().splitlines()[0]
    assert header == "t_s,vehicle,kind,x_m,y_m,lane,speed_mps,accel_mps2"
