"""The learned response model (planner.response): prior, Laplace update, stubborn flag."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from planner.response import (
    ManeuverEvidence,
    ResponseModel,
    ResponsePrior,
    StubbornRule,
    laplace_update,
    sigmoid,
)

PAPER_PRIOR = ResponsePrior(proclivity=0.3, w_q=1.0, w_c=0.5, w_i=0.5)


def evidence_of(
    rng: np.random.Generator, theta: np.ndarray, ticks: int, start_c: float
) -> ManeuverEvidence:
    """A maneuver of a driver whose true response is sigma(theta . x): M_i ~ Bernoulli."""
    global_cost = rng.uniform(0.0, 1.0, ticks)
    individual = start_c + rng.uniform(0.0, 2.0, ticks)
    p = sigmoid(theta[0] + theta[1] * global_cost + theta[2] * individual)
    m = (rng.random(ticks) < p).astype(float)
    return ManeuverEvidence(tuple(global_cost), tuple(individual), tuple(m))


def test_the_prior_passes_through_eq5_at_zero_and_unit_costs() -> None:
    model = ResponseModel.from_prior(PAPER_PRIOR)
    mean = model.mean_array()
    for (c, i), paper in (((0, 0), 0.3), ((1, 0), 0.8), ((0, 1), 0.8)):
        assert float(sigmoid(np.array(mean @ [1.0, c, i]))) == pytest.approx(paper)
    # clamped where eq. 5 clips: a never-complier's prior is 0.02, not 0
    zero = ResponsePrior(proclivity=0.0, w_q=1.0, w_c=0.5, w_i=0.5).mean()
    assert float(sigmoid(np.array(zero[0]))) == pytest.approx(0.02)


@pytest.mark.parametrize(
    "changes",
    [{"proclivity": 1.2}, {"proclivity": -0.1}, {"w_c": math.nan}, {"sd_sensitivity": 0.0}],
)
def test_a_prior_outside_its_range_is_refused(changes: dict[str, float]) -> None:
    values = {"proclivity": 0.3, "w_q": 1.0, "w_c": 0.5, "w_i": 0.5} | changes
    with pytest.raises(ValueError, match="must"):
        ResponsePrior(**values)


@pytest.mark.parametrize(
    ("c", "i", "m"),
    [((0.0,), (0.0, 1.0), (1.0,)), ((math.inf,), (0.0,), (1.0,)), ((0.0,), (0.0,), (1.5,))],
)
def test_evidence_that_cannot_be_fitted_is_refused(c: tuple, i: tuple, m: tuple) -> None:
    with pytest.raises(ValueError):
        ManeuverEvidence(c, i, m)


def test_the_newton_map_is_scipys_map_and_the_covariance_its_inverse_hessian() -> None:
    rng = np.random.default_rng(3)
    e = evidence_of(rng, np.array([-1.0, 1.5, 0.8]), 60, 0.0)
    prior = ResponseModel.from_prior(PAPER_PRIOR)
    m0, s0 = prior.mean_array(), prior.covariance_array()
    x, y = e.design(), np.array(e.compliance)
    precision = np.linalg.inv(s0)

    def negative(t: np.ndarray) -> float:
        z = x @ t
        ll = np.sum(y * -np.logaddexp(0, -z) + (1 - y) * -np.logaddexp(0, z))
        return float(-ll + 0.5 * (t - m0) @ precision @ (t - m0))

    reference = minimize(negative, m0, method="BFGS", options={"gtol": 1e-9})
    mean, covariance, converged = laplace_update(m0, s0, x, y)
    assert converged
    np.testing.assert_allclose(mean, reference.x, atol=1e-5)
    p = sigmoid(x @ reference.x)
    hessian = (x.T * (p * (1 - p))) @ x + precision
    np.testing.assert_allclose(covariance, np.linalg.inv(hessian), rtol=1e-4)


def test_fifty_maneuvers_find_the_drivers_true_response() -> None:
    rng = np.random.default_rng(11)
    truth = np.array([-2.0, 0.4, 1.2])
    model = ResponseModel.from_prior(PAPER_PRIOR)
    for n in range(50):
        model = model.update(evidence_of(rng, truth, 40, 0.05 * n))
    sd = np.sqrt(np.diag(model.covariance_array()))
    assert np.all(np.abs(model.mean_array() - truth) < 3 * sd)
    assert np.all(sd < 0.5)
    assert model.maneuvers == 50 and model.ticks == 2000
    assert model.highest_costs[1] > 2.0


def test_per_maneuver_updates_come_close_to_one_batch_fit() -> None:
    rng = np.random.default_rng(5)
    truth = np.array([0.0, 1.0, 1.0])
    chunks = [evidence_of(rng, truth, 30, 0.0) for _ in range(8)]
    sequential = ResponseModel.from_prior(PAPER_PRIOR)
    for e in chunks:
        sequential = sequential.update(e)
    whole = ManeuverEvidence(
        tuple(v for e in chunks for v in e.global_cost),
        tuple(v for e in chunks for v in e.individual_cost),
        tuple(v for e in chunks for v in e.compliance),
    )
    batch = ResponseModel.from_prior(PAPER_PRIOR).update(whole)
    np.testing.assert_allclose(sequential.mean_array(), batch.mean_array(), atol=0.1)


def test_a_history_without_variety_keeps_the_prior_where_it_says_nothing() -> None:
    """One maneuver, every tick the same (zero costs, complied): the slopes are not
    identified and keep the prior's spread; the fit is finite and converged."""
    prior = ResponseModel.from_prior(PAPER_PRIOR)
    e = ManeuverEvidence((0.0,) * 20, (0.0,) * 20, (1.0,) * 20)
    after = prior.update(e)
    assert after.converged
    assert after.mean[0] > prior.mean[0]  # complied: higher proclivity
    # a slope moves only with the intercept's correlation; its prior spread is kept
    assert after.covariance[1][1] == pytest.approx(prior.covariance[1][1], rel=1e-9)
    assert all(math.isfinite(v) for row in after.covariance for v in row)


def test_a_maneuver_without_ticks_only_counts() -> None:
    prior = ResponseModel.from_prior(PAPER_PRIOR)
    after = prior.update(ManeuverEvidence((), (), ()))
    assert after.mean == prior.mean and after.maneuvers == 1 and after.ticks == 0


def _rising_costs_driver(q: float, w: float, maneuvers: int, seed: int) -> ResponseModel:
    """A driver of eq. 5 with its own q and weights, one maneuver per trip, shown ever
    higher costs while it does not comply (eq. 2's c_i climbs by beta (1 - M), from c_i(0)
    = 0 on each trip)."""
    rng = np.random.default_rng(seed)
    model = ResponseModel.from_prior(PAPER_PRIOR)
    for _ in range(maneuvers):
        c = 0.0
        cs, ms = [], []
        for _ in range(40):
            p = min(1.0, max(0.0, q + w * 0.3 + w * c))
            m = float(rng.random() < p)
            cs.append(c)
            ms.append(m)
            c = max(0.0, c + 0.1 * (1.0 - m))
        model = model.update(ManeuverEvidence((0.3,) * 40, tuple(cs), tuple(ms)))
    return model


def test_a_stubborn_driver_is_flagged_and_a_responsive_one_is_not() -> None:
    rule = StubbornRule()
    stubborn = _rising_costs_driver(0.0, 0.05, 10, seed=1)
    responsive = _rising_costs_driver(0.3, 0.5, 10, seed=1)
    assert stubborn.stubborn(rule)
    assert not responsive.stubborn(rule)
    # no verdict before min_maneuvers
    early = _rising_costs_driver(0.0, 0.05, 2, seed=1)
    assert not early.stubborn(rule)


def test_a_driver_never_pressed_is_not_called_stubborn() -> None:
    model = ResponseModel.from_prior(PAPER_PRIOR)
    for _ in range(5):
        model = model.update(ManeuverEvidence((0.0,) * 30, (0.0,) * 30, (0.0,) * 30))
    assert model.chance_below(0.0, 0.0, 0.5) > 0.9  # it does not comply ...
    assert not model.stubborn(StubbornRule())  # ... but was never pressed


def test_the_evidence_weighs_eq5_as_given_against_the_learned_curve() -> None:
    """A driver that is eq. 5 with the operator's values brings the average back to eq. 5;
    one that is not hands it to the learned curve."""
    rng = np.random.default_rng(2)
    right = ResponseModel.from_prior(PAPER_PRIOR)
    wrong = ResponseModel.from_prior(ResponsePrior(proclivity=0.9, w_q=1.0, w_c=0.5, w_i=0.5))
    for _ in range(10):
        c = rng.uniform(0.0, 1.0, 40)
        p = np.clip(0.3 + 0.5 * c, 0, 1)
        m = (rng.random(40) < p).astype(float)
        e = ManeuverEvidence(tuple(np.zeros(40)), tuple(c), tuple(m))
        right, wrong = right.update(e), wrong.update(e)
    assert right.prior_weight > 0.75  # a logistic fits [0.3, 0.8] nearly as well
    assert wrong.prior_weight < 1e-6
    assert wrong.probability(0.0, 0.0) == pytest.approx(wrong.learned_probability(0.0, 0.0))


def test_a_model_survives_its_plain_values() -> None:
    rng = np.random.default_rng(4)
    model = ResponseModel.from_prior(PAPER_PRIOR).update(
        evidence_of(rng, np.array([0.0, 1.0, 1.0]), 30, 0.0)
    )
    again = ResponseModel.from_prior(PAPER_PRIOR).from_dict(model.as_dict())
    assert again == model
    with pytest.raises(ValueError, match="format"):
        ResponseModel.from_dict(model.as_dict() | {"version": 99})
