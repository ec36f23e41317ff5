"""Unit and property tests of the compliance loop (paper eqs. 1-6, 18, Remark 1)."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.compliance import (
    Agent,
    AgentAverage,
    ComplianceController,
    ComplianceMeasure,
    ComplianceParams,
    ControllerMode,
    clip_probability,
    compliance_probability,
    global_cost_update,
    individual_cost_update,
    macroscopic_compliance,
    microscopic_compliance,
    windowed_average,
)

PAPER = dict(alpha=0.2, beta=0.1, gamma=0.7, q_star=1.0, w_q=1.0, w_c=0.5, w_i=0.5, e_max=0.2)
unit = st.floats(0.0, 1.0)


def params(**changes: object) -> ComplianceParams:
    return ComplianceParams(**{**PAPER, **changes})  # type: ignore[arg-type]


def test_p_is_the_clipped_identity() -> None:  # eq. 6
    assert clip_probability(-0.3) == 0.0
    assert clip_probability(0.0) == 0.0
    assert clip_probability(0.42) == 0.42
    assert clip_probability(1.0) == 1.0
    assert clip_probability(7.0) == 1.0
    with pytest.raises(ValueError):
        clip_probability(math.nan)


def test_probability_weights_the_three_terms() -> None:  # eq. 5
    assert compliance_probability(0.3, 0.2, 0.4, 1.0, 0.5, 0.5) == pytest.approx(0.6)
    assert compliance_probability(0.9, 0.5, 0.5, 1.0, 0.5, 0.5) == 1.0


def test_microscopic_compliance() -> None:  # eq. 18
    assert microscopic_compliance(0.0, 0.2) == 1.0
    assert microscopic_compliance(0.05, 0.2) == pytest.approx(0.75)
    assert microscopic_compliance(0.2, 0.2) == 0.0
    assert microscopic_compliance(5.0, 0.2) == 0.0
    with pytest.raises(ValueError):
        microscopic_compliance(-1.0, 0.2)
    with pytest.raises(ValueError):
        microscopic_compliance(0.1, 0.0)


def test_macroscopic_compliance() -> None:  # Remark 1
    assert macroscopic_compliance(0.19, 0.2) == 1.0
    assert macroscopic_compliance(0.21, 0.2) == 0.0


def test_windowed_average_is_eq3_with_m_of_j() -> None:
    """The recursion equals (1 - gamma) sum_j gamma^(k-j) M(j) + gamma^k Mbar(0)."""
    gamma, measured = 0.7, [0.2, 0.9, 0.5, 1.0, 0.0, 0.3]
    mbar = 0.0
    for m in measured:
        mbar = windowed_average(mbar, m, gamma)
    k = len(measured)
    closed = (1 - gamma) * sum(gamma ** (k - j) * measured[j - 1] for j in range(1, k + 1))
    assert mbar == pytest.approx(closed)
    # started from zero, a fully compliant agent only reaches 1 - gamma^k (the paper's slip)
    mbar = 0.0
    for _ in range(5):
        mbar = windowed_average(mbar, 1.0, gamma)
    assert mbar == pytest.approx(1 - gamma**5)


def test_cost_updates() -> None:  # eqs. 1-2
    assert global_cost_update(0.1, [1.0, 0.5, 1.0, 0.5], 0.2, 1.0) == pytest.approx(0.15)
    assert global_cost_update(0.1, [], 0.2, 1.0) == 0.1
    assert individual_cost_update(0.0, 0.4, 0.1, 1.0) == pytest.approx(0.06)
    # above the target compliance the cost falls again
    assert individual_cost_update(0.5, 1.0, 0.1, 0.8) == pytest.approx(0.48)


def test_params_are_validated() -> None:
    with pytest.raises(ValueError):
        params(gamma=1.0)
    with pytest.raises(ValueError):
        params(alpha=0.0)
    with pytest.raises(ValueError):
        params(w_c=1.5)
    with pytest.raises(ValueError):
        params(e_max=-1.0)


def agents() -> list[Agent]:
    return [Agent("1", True, 0.0), Agent("2", False, 1.0), Agent("4", True, 0.3)]


def test_controller_first_steps_by_hand() -> None:
    loop = ComplianceController(params(), agents())
    assert loop.state.compliance_probability == {"1": 0.0, "2": 1.0, "4": 0.3}
    # t_0: no earlier reference, every error is zero
    s0 = loop.step({"1": 0.0, "2": 0.0, "4": 0.0})
    assert s0.global_cost == 0.0 and s0.individual_cost["4"] == 0.0
    # t_1: HDV 4 off by half of e_max, a CAV's error never counts against it
    s1 = loop.step({"1": 0.0, "2": 0.5, "4": 0.1})
    assert s1.compliance == {"1": 1.0, "2": 1.0, "4": 0.5}
    assert s1.compliance_avg["4"] == pytest.approx(0.7 + 0.3 * 0.5)
    assert s1.global_cost == pytest.approx(0.2 * (1 - 2.5 / 3))
    assert s1.individual_cost["4"] == pytest.approx(0.1 * (1 - 0.85))
    assert s1.individual_cost["1"] == 0.0
    # eq. 5: the probability after this step still uses the costs in force at t_1
    assert s1.compliance_probability["4"] == pytest.approx(0.3)
    s2 = loop.step({"1": 0.0, "2": 0.0, "4": 0.0})
    assert s2.compliance_probability["4"] == pytest.approx(0.3 + 0.5 * s1.global_cost + 0.5 * 0.015)
    assert s2.compliance_probability["1"] == pytest.approx(0.5 * s1.global_cost)


def test_average_over_humans_only() -> None:
    loop = ComplianceController(params(average_over=AgentAverage.HUMAN), agents())
    loop.step({"1": 0.0, "2": 0.0, "4": 0.1})
    assert loop.state.global_cost == pytest.approx(0.2 * (1 - 1.5 / 2))


def test_macroscopic_measure_in_the_loop() -> None:
    loop = ComplianceController(params(measure=ComplianceMeasure.MACROSCOPIC), agents())
    state = loop.step({"1": 0.0, "2": 0.0, "4": 0.3})
    assert state.compliance["4"] == 0.0


@pytest.mark.parametrize(
    ("mode", "global_moves", "local_moves"),
    [
        (ControllerMode.BOTH, True, True),
        (ControllerMode.LOCAL, False, True),
        (ControllerMode.GLOBAL, True, False),
        (ControllerMode.NONE, False, False),
    ],
)
def test_modes_switch_the_controllers(
    mode: ControllerMode, global_moves: bool, local_moves: bool
) -> None:
    loop = ComplianceController(params(), agents(), mode)
    for _ in range(5):
        loop.step({"1": 0.0, "2": 0.0, "4": 0.15})
    assert (loop.state.global_cost > 0) is global_moves
    assert (loop.state.individual_cost["4"] > 0) is local_moves
    assert loop.state.individual_cost["1"] == 0.0


def test_unknown_agent_is_refused() -> None:
    loop = ComplianceController(params(), agents())
    with pytest.raises(ValueError, match="unknown"):
        loop.step({"9": 0.0})


def test_state_resumes() -> None:
    """A controller built on a saved state continues exactly like the original."""
    a = ComplianceController(params(), agents())
    errors = [{"1": 0.0, "2": 0.0, "4": e} for e in (0.0, 0.1, 0.15, 0.05, 0.2, 0.0)]
    for e in errors[:3]:
        a.step(e)
    b = ComplianceController(params(), agents(), state=a.state)
    for e in errors[3:]:
        assert a.step(e) == b.step(e)


@given(st.floats(-10, 10), st.floats(-10, 10))
def test_p_is_monotone_and_bounded(x: float, y: float) -> None:
    px, py = clip_probability(x), clip_probability(y)
    assert 0.0 <= px <= 1.0
    if x <= y:
        assert px <= py


@given(q=unit, c=st.floats(-5, 5), ci=st.floats(-5, 5), dc=st.floats(0, 5))
def test_probability_monotone_in_each_argument(q: float, c: float, ci: float, dc: float) -> None:
    base = compliance_probability(q, c, ci, 1.0, 0.5, 0.5)
    assert compliance_probability(q, c + dc, ci, 1.0, 0.5, 0.5) >= base
    assert compliance_probability(q, c, ci + dc, 1.0, 0.5, 0.5) >= base
    assert compliance_probability(min(1.0, q + dc), c, ci, 1.0, 0.5, 0.5) >= base


@given(st.lists(st.floats(0.0, 10.0), min_size=1, max_size=60), unit, st.floats(0.01, 0.99))
def test_loop_keeps_its_bounds(errors: list[float], q: float, gamma: float) -> None:
    loop = ComplianceController(params(gamma=gamma), [Agent("h", True, q), Agent("a", False, 1)])
    previous_local = 0.0
    for e in errors:
        state = loop.step({"h": e, "a": e})
        assert 0.0 <= state.compliance["h"] <= 1.0
        assert 0.0 <= state.compliance_avg["h"] <= 1.0
        assert 0.0 <= state.compliance_probability["h"] <= 1.0
        assert state.compliance_probability["a"] == 1.0 and state.compliance_avg["a"] == 1.0
        # with Q* = 1 the costs can only grow
        assert state.individual_cost["h"] >= previous_local - 1e-12
        previous_local = state.individual_cost["h"]
