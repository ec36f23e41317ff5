"""Regions of road (planner/regions.py): checked, located, and one C(k) moved by every
maneuver ticked in a region at an instant."""

from __future__ import annotations

import math

import pytest

from planner.compliance import global_cost_update
from planner.regions import DEFAULT_REGION, Region, RegionError, Regions, step


def test_a_position_belongs_to_the_region_it_lies_in_or_to_the_default() -> None:
    regions = Regions(
        [Region("east", "A1", 1000.0, math.inf), Region("west", "A1", 0.0, 1000.0)],
        contiguous=["A1"],
    )
    assert regions.locate("A1", 0.0) == "west"
    assert regions.locate("A1", 999.99) == "west"
    assert regions.locate("A1", 1000.0) == "east"  # [x_start, x_end): the next one's
    assert regions.locate("A1", -5.0) == DEFAULT_REGION
    assert regions.locate("B2", 500.0) == DEFAULT_REGION
    assert regions.ids() == [DEFAULT_REGION, "west", "east"]
    assert Regions().locate("A1", 1e6) == DEFAULT_REGION  # no regions: the paper's one SP


@pytest.mark.parametrize(
    ("regions", "contiguous", "message"),
    [
        ([Region("a", "A1", 0, 100), Region("a", "A1", 100, 200)], [], "'a': the id is taken"),
        ([Region(DEFAULT_REGION, "A1", 0, 100)], [], "the id is taken"),
        ([Region("a", "A1", 100, 100)], [], "below x_end_m"),
        ([Region("a", "A1", -math.inf, 100)], [], "must be finite"),
        ([Region("a", "A1", 0, 150), Region("b", "A1", 100, 200)], [], "'a' and 'b' overlap"),
        ([Region("a", "A1", 0, 100), Region("b", "A1", 120, 200)], ["A1"], "no region holds"),
        ([Region("a", "A1", 0, 100)], ["B2"], "'B2' is declared contiguous"),
    ],
)
def test_a_set_of_regions_that_cannot_be_is_refused_by_name(
    regions: list[Region], contiguous: list[str], message: str
) -> None:
    with pytest.raises(RegionError, match=message):
        Regions(regions, contiguous)


def test_a_gap_is_allowed_where_the_road_is_not_declared_contiguous() -> None:
    regions = Regions([Region("a", "A1", 0, 100), Region("b", "A1", 120, 200)])
    assert regions.locate("A1", 110) == DEFAULT_REGION


def test_one_instant_moves_a_region_once_by_every_maneuver_ticked_in_it() -> None:
    """Two maneuvers side by side: C(k+1) is eq. 1 over the agents of both, not two
    different global costs."""
    first, second = {"h1": 1.0, "h2": 0.0}, {"h3": 0.2}
    cost, movers = step(0.2, [first, second], alpha=0.5, q_star=0.9)
    assert movers == ["h1", "h2", "h3"]
    assert cost == pytest.approx(global_cost_update(0.2, [1.0, 0.0, 0.2], 0.5, 0.9))
    assert cost == pytest.approx(0.2 + 0.5 * (0.9 - 0.4))
    alone, _ = step(0.2, [first], alpha=0.5, q_star=0.9)
    assert alone != cost  # the second maneuver's driver moved the region too


def test_an_instant_with_nobody_measured_keeps_the_cost() -> None:
    assert step(0.3, [], alpha=0.5, q_star=0.9) == (0.3, [])
    assert step(0.3, [{}], alpha=0.5, q_star=0.9) == (0.3, [])


def test_an_agent_measured_by_two_maneuvers_counts_once_with_its_lower_compliance() -> None:
    cost, movers = step(0.0, [{"h1": 1.0}, {"h1": 0.0}], alpha=1.0, q_star=1.0)
    assert movers == ["h1"] and cost == pytest.approx(1.0)
