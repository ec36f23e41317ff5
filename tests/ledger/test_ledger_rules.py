"""The charge and redistribution rules (pure functions, no database)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ledger.errors import InvalidInput
from ledger.rules import ChargeRule, redistribution_shares

rules = st.builds(
    ChargeRule,
    charge_fraction_per_tick=st.floats(0.0, 1.0),
    deviation_exponent=st.floats(0.1, 4.0),
    cost_weight=st.floats(0.0, 10.0),
)
compliance = st.floats(0.0, 1.0)
costs = st.floats(-5.0, 5.0)


@given(rules, st.integers(0, 10**6), st.data(), costs)
def test_no_charge_for_full_compliance(rule: ChargeRule, toll: int, data, cost: float) -> None:
    charged = data.draw(st.integers(0, toll))
    assert rule.charge_tokens(toll, charged, 1.0, cost) == 0


@given(rules, st.integers(0, 10**6), st.data(), compliance, compliance, costs)
def test_more_deviation_never_costs_less(
    rule: ChargeRule, toll: int, data, m_a: float, m_b: float, cost: float
) -> None:
    charged = data.draw(st.integers(0, toll))
    low, high = sorted((m_a, m_b))
    more = rule.charge_tokens(toll, charged, low, cost)
    less = rule.charge_tokens(toll, charged, high, cost)
    assert 0 <= less <= more <= toll - charged


@given(rules, st.integers(1, 10**4), st.lists(st.tuples(compliance, costs), max_size=60))
def test_cumulative_charges_never_exceed_the_toll(rule: ChargeRule, toll: int, ticks) -> None:
    charged = 0
    for m_i, c_i in ticks:
        charged += rule.charge_tokens(toll, charged, m_i, c_i)
    assert 0 <= charged <= toll


def test_default_rule_numbers() -> None:
    rule = ChargeRule()
    assert rule.charge_tokens(100, 0, 0.0, 0.0) == 10
    assert rule.charge_tokens(100, 0, 0.9, 0.0) == 1
    assert rule.charge_tokens(100, 95, 0.0, 0.0) == 5
    assert rule.charge_tokens(5, 0, 0.5, 0.0) == 0  # floor(0.25)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"charge_fraction_per_tick": 1.5},
        {"charge_fraction_per_tick": float("nan")},
        {"deviation_exponent": 0.0},
        {"cost_weight": -1.0},
    ],
)
def test_bad_rule_parameters_are_refused(kwargs) -> None:
    with pytest.raises(InvalidInput):
        ChargeRule(**kwargs)


@given(st.integers(0, 10**6), st.dictionaries(st.text("abc", min_size=1), st.integers(0, 10**4)))
def test_redistribution_never_pays_out_more_than_collected(collected: int, kept) -> None:
    shares = redistribution_shares(collected, kept)
    assert sum(shares.values()) <= collected
    assert all(share > 0 and kept[v] > 0 for v, share in shares.items())


def test_redistribution_example() -> None:
    assert redistribution_shares(10, {"a": 30, "b": 10, "c": 0}) == {"a": 7, "b": 2}
    assert redistribution_shares(10, {"a": 0}) == {}
