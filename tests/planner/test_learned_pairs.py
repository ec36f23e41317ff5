"""Planning with what was learned: the merge's chance constraint and the stubborn driver
planned around (planner.response.LearnedResponses); off, the paper's choice."""

from __future__ import annotations

from planner.options import PairOption, argmin
from planner.problems import SolveStatus
from planner.record import Phase
from planner.response import (
    LearnedResponses,
    ManeuverEvidence,
    ResponseModel,
    ResponsePrior,
    evidence_of,
)
from sim.closed_loop import build_process, build_world
from sim.scenario import Scenario

PRIOR = ResponsePrior(proclivity=0.3, w_q=1.0, w_c=0.5, w_i=0.5)


def _option(index: int, front: str | None, rear: str | None, cost: float) -> PairOption:
    return PairOption(index, front, rear, SolveStatus.OPTIMAL, cost, 0)


def _never_complies(maneuvers: int = 5) -> ResponseModel:
    model = ResponseModel.from_prior(PRIOR)
    for _ in range(maneuvers):
        costs = tuple(0.1 * k for k in range(40))
        model = model.update(ManeuverEvidence((0.5,) * 40, costs, (0.0,) * 40))
    return model


def test_the_chance_constraint_passes_over_a_cheaper_pair_its_driver_would_not_make() -> None:
    cheap = _option(1, "2", "4", 1.0)  # 4 yields: the learned model says it will not
    dear = _option(2, "4", "5", 1.5)
    cav_only = _option(3, "5", None, 2.0)
    learned = LearnedResponses({"4": _never_complies()}, min_success=0.5)
    assert learned.success(cheap, 0.5, {"4": 3.0}) < 0.5
    assert learned.choose([cheap, dear, cav_only], 0.5, {"4": 3.0}) is cav_only
    # nothing learned of a driver: eq. 16's argmin
    assert LearnedResponses({}).choose([cheap, dear, cav_only], 0.5, {}) is cheap
    # no pair meets the constraint: the argmin of the feasible ones still merges
    assert learned.choose([cheap, dear], 0.5, {"4": 3.0}) is argmin([cheap, dear])


def test_a_stubborn_driver_is_no_pairs_member_while_another_pair_is_feasible() -> None:
    learned = LearnedResponses({}, stubborn=frozenset({"4"}))
    options = [_option(1, "2", "4", 1.0), _option(3, "5", None, 3.0)]
    assert learned.success(options[0], 0.0, {}) == 0.0
    assert learned.choose(options, 0.0, {}).rear_id is None  # type: ignore[union-attr]


def test_the_process_plans_around_a_stubborn_driver_and_says_so(paper: Scenario) -> None:
    """The paper's t_0 with HDV 4 flagged stubborn: the pair of the paper (with 4) is
    passed over, and the tick's notes say why; without it the paper's pair stays."""
    plain = build_process(paper)
    world = build_world(paper)
    first = plain.tick(0.0, world.states())
    assert first.pair is not None and "4" in (first.pair.front_id, first.pair.rear_id)

    learned = build_process(paper)
    learned.learned = LearnedResponses({"4": _never_complies()}, stubborn=frozenset({"4"}))
    record = learned.tick(0.0, build_world(paper).states())
    assert record.pair is not None and "4" not in (record.pair.front_id, record.pair.rear_id)
    assert any("4 is flagged stubborn" in note for note in record.notes)
    assert any("chosen over" in note for note in record.notes)


def test_a_maneuvers_evidence_pairs_the_costs_shown_with_the_next_measurement(
    paper: Scenario,
) -> None:
    """The paper's run: HDV 4 (the pair's rear) has for evidence (C(k), c_4(k)) of tick k
    and M_4 of tick k+1 while C waits for its gap (not while C moves laterally); HDV 1,
    never in the pair, none."""
    from sim.closed_loop import run_closed_loop

    records = list(run_closed_loop(paper).records)
    e = evidence_of(records, "4")
    assessed = [r for r in records if r.assessment is not None and "4" in r.assessment.agents]
    assert all(r.pair is not None and r.pair.rear_id == "4" for r in assessed)
    asked = [r for r in assessed if r.phase is Phase.LONGITUDINAL]
    assert 0 < len(asked) < len(assessed)  # C's lateral move follows
    # each longitudinal tick is evidence, measured at the next (the first lateral one too)
    assert e.ticks == len(asked)
    assert evidence_of(records, "1").ticks == 0
    k = 3
    assert e.individual_cost[k] == records[k].costs_in_force.individual_cost["4"]
    assert e.compliance[k] == records[k + 1].assessment.agents["4"].compliance  # type: ignore[union-attr]
    assert evidence_of(records, "nobody").ticks == 0
    model = ResponseModel.from_prior(PRIOR).update(e)
    assert model.ticks == e.ticks


def test_a_tick_that_chose_no_pair_asked_its_last_pair_for_nothing(paper: Scenario) -> None:
    """A record keeps the last pair when a tick chooses none (its blocker says why): such a
    tick is no evidence on that pair's drivers; a tick held back by eq. 20 is."""
    from dataclasses import replace

    from planner.record import Blocker
    from sim.closed_loop import run_closed_loop

    records = list(run_closed_loop(paper).records)
    before = evidence_of(records, "4").ticks
    no_pair = [replace(r, blocker=Blocker.NO_GAP_REAR) if 3 <= r.k < 8 else r for r in records]
    assert evidence_of(no_pair, "4").ticks == before - 5
    held = [replace(r, blocker=Blocker.EQ20_REAR) if 3 <= r.k < 8 else r for r in records]
    assert evidence_of(held, "4").ticks == before


def test_planning_with_the_model_the_record_carries_the_learned_p(paper: Scenario) -> None:
    """P_i of a modelled driver in the record is the learned one under the costs in force
    (the P_i eq. 19 takes); eq. 5's otherwise."""
    model = _never_complies()
    plain = build_process(paper).tick(0.0, build_world(paper).states())
    process = build_process(paper)
    process.learned = LearnedResponses({"4": model})
    record = process.tick(0.0, build_world(paper).states())
    assert plain.assessment is not None and record.assessment is not None
    costs = record.costs_in_force
    expected = model.probability(costs.global_cost, costs.individual_cost["4"])
    assert record.assessment.agents["4"].compliance_probability == expected
    assert plain.assessment.agents["4"].compliance_probability == 0.3  # eq. 5: q_4
    assert record.assessment.agents["1"] == plain.assessment.agents["1"]  # no model of 1


def _always_complies(maneuvers: int = 5) -> ResponseModel:
    model = ResponseModel.from_prior(ResponsePrior(proclivity=0.9, w_q=1.0, w_c=0.5, w_i=0.5))
    for _ in range(maneuvers):
        costs = tuple(0.1 * k for k in range(40))
        model = model.update(ManeuverEvidence((0.5,) * 40, costs, (1.0,) * 40))
    return model


def test_eq19_forecasts_a_driver_who_will_not_yield_and_the_sp_merges_elsewhere(
    paper: Scenario,
) -> None:
    """The paper's t_0, with no chance constraint to speak of (min_success 0): HDV 4, the
    paper pair's rear, learned never to comply, is forecast by eq. 19 to leave C short of
    eq. 20 at t_f, so the SP takes a pair that its forecast says will open; a driver learned
    to comply is forecast to open the paper's gap, and the paper's pair stays."""
    from planner.forecast import MergeForecaster

    world = build_world(paper)
    plain = build_process(paper).tick(0.0, world.states())
    assert plain.pair is not None and plain.pair.rear_id == "4"

    stubborn_like = build_process(paper)
    stubborn_like.learned = LearnedResponses({"4": _never_complies()}, min_success=0.0)
    record = stubborn_like.tick(0.0, build_world(paper).states())
    assert record.pair is not None and "4" not in (record.pair.front_id, record.pair.rear_id)
    assert any("eq. 19 forecasts it" in note for note in record.notes)
    plan = stubborn_like.last_plan
    assert plan is not None
    forecaster = MergeForecaster(
        stubborn_like.planner.vehicle_ocp,
        paper.planner_params().safety.distance_m,
        {v: info.desired_speed_mps for v, info in stubborn_like.info.items()},
    )
    paper_pair = next(o for o in plan.options if o.rear_id == "4" and o.front_id == "3")
    learned_p = stubborn_like.learned.probabilities(0.0, {})
    assert learned_p["4"] < 0.2
    short = forecaster.forecast(paper_pair, learned_p)
    assert short is not None and short.rear_short_m > 1.0  # 4 keeps its speed: no gap
    complies = forecaster.forecast(paper_pair, {"4": 1.0})
    assert complies is not None and complies.short_m < 1e-6  # its reference opens it

    willing = build_process(paper)
    willing.learned = LearnedResponses({"4": _always_complies()}, min_success=0.0)
    again = willing.tick(0.0, build_world(paper).states())
    assert again.pair is not None and (again.pair.front_id, again.pair.rear_id) == (
        plain.pair.front_id,
        plain.pair.rear_id,
    )
