"""Human drivers who come back (sim_client.sumo.drivers) and rounds on one service
(sim_client.sumo.rounds): the population is drawn once, whatever the run's seed; a vehicle
takes the driver off the road longest; run after run the SP meets the same drivers, each
trip its own period, the ledger whole."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.scenario import ScenarioError
from sim_client.sumo.drivers import Population
from sim_client.sumo.network import VehicleSpec
from sim_client.sumo.rounds import play_rounds
from sim_client.sumo.run import RunMode, co_service, run_modes
from sim_client.sumo.scenario import CoScenario, load_co_scenario
from tests.sim_client.test_sumo import needs_sumo


def _highway(drivers: int | None, duration_s: float = 30.0, seed: int = 7) -> CoScenario:
    co, _ = load_co_scenario("highway")
    assert co.demand is not None
    data = co.model_dump()
    data["demand"] = {**data["demand"], "drivers": drivers}
    data["sumo"] = {**data["sumo"], "duration_s": duration_s}
    data["meta"] = {**data["meta"], "seed": seed}
    return CoScenario.model_validate(data)


def test_the_population_is_drawn_once_and_a_vehicle_takes_the_driver_off_the_road_longest() -> None:
    demand = _highway(3).demand
    assert demand is not None
    population = Population(demand)
    first = [population.take(v) for v in ("a", "b", "c")]
    assert [d.id for d in first] == ["driver-0", "driver-1", "driver-2"]
    population.leave("b")
    population.leave("a")
    assert population.take("d").id == "driver-1"  # off the road longest
    assert population.take("e").id == "driver-0"
    grown = population.take("f")  # every driver on the road: a new one
    assert grown.id == "driver-3" and population.grown == 1
    population.leave("nobody")  # a vehicle without a driver (a CAV): nothing happens
    # the same people whatever the run's seed; grown drivers drawn in the same order too
    again = Population(_highway(3, seed=99).demand)  # type: ignore[arg-type]
    again.grow_to(4)
    assert again.drivers == population.drivers
    stubborn = Population(demand.model_copy(update={"drivers": 400})).drivers
    share = sum(d.response_weights is not None for d in stubborn) / len(stubborn)
    assert abs(share - demand.stubborn_share) < 0.06
    spec = first[0].drives(VehicleSpec("hdv.1", "HDV", 0.0, 0, None, 25.0, 30.0, 0.5, None))
    assert (spec.proclivity, spec.response_weights) == (
        first[0].proclivity,
        first[0].response_weights,
    )


def test_rounds_refuse_what_they_cannot_play_in_one_line(tmp_path: Path) -> None:
    co, ccc = load_co_scenario("highway")
    with pytest.raises(ScenarioError, match="rounds need \\[demand\\] drivers"):
        play_rounds(co, ccc, tmp_path, RunMode.SP, [1], "plan")
    with pytest.raises(ScenarioError, match="plays no SP"):
        play_rounds(_highway(5), ccc, tmp_path, RunMode.LC2013, [1], "plan")
    with pytest.raises(ScenarioError, match="one of off, learn, plan"):
        play_rounds(_highway(5), ccc, tmp_path, RunMode.SP, [1], "always")
    with pytest.raises(ScenarioError, match="at least one seed"):
        play_rounds(_highway(5), ccc, tmp_path, RunMode.SP, [], "plan")


@pytest.mark.slow
@needs_sumo
def test_the_same_drivers_come_back_run_after_run_on_one_service(tmp_path: Path) -> None:
    """Two runs of different seeds on one service, five returning drivers: every human
    vehicle is driven by one of them (or by one drawn as the population grew), each
    driver is registered once and topped up once a trip's run, and its trips are periods
    of their own, all closed; the ledger verifies."""
    _, ccc = load_co_scenario("highway")
    (tmp_path / "sp").mkdir()
    with co_service(ccc, tmp_path / "sp", None, None) as service:
        first = run_modes(_highway(5, seed=1), ccc, tmp_path / "1", [RunMode.SP], service)
        second = run_modes(
            _highway(5, seed=2), ccc, tmp_path / "2", [RunMode.SP], service, offset_s=40.0
        )
        for (run,) in (first, second):
            assert run.summary["ledger_verified"] is True
            humans = run.summary["tokens"]
            trips = sum(t["committed"] for t in humans.values()) // 20
            assert trips >= 5  # at least the population drove
        wallet = service.auditor.wallet("driver-0")
        assert wallet.is_human
        assert wallet.credits_posted_tokens >= 2 * 200  # a top-up in each run
        assert wallet.debits_pending_tokens == 0  # every trip settled
        assert service.auditor.verify().clean
