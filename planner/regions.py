"""Regions of road: where the SP's global cost C(k) (eq. 1) is one.

The paper's C(k) is the SP's, moved by the mean compliance of every agent it measures.
An SP over many kilometres runs one C(k) per region: the operator cuts each road into
stretches ``[x_start, x_end)`` and every position belongs to the region it lies in, or to
the default region where none is declared (so a deployment without regions is one region,
as the paper's SP is).

A region's instant t_k closes over every maneuver ticked in it at t_k: each maneuver's
tick measures its agents with the C(k) in force (eq. 5 reads the costs at t_k), and the
region moves once, ``C(k+1) = C(k) + alpha (Q* - mean M_j(k))`` over all of them
(``step``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from planner.compliance import global_cost_update

DEFAULT_REGION = "default"
"""The region of every position that no declared region holds."""


class RegionError(ValueError):
    """A set of regions that cannot be: its message names the region and what is wrong."""


@dataclass(frozen=True)
class Region:
    region_id: str
    road: str
    x_start_m: float
    x_end_m: float
    """Exclusive; ``math.inf`` for a stretch open at its far end."""

    def holds(self, road: str, x_m: float) -> bool:
        return road == self.road and self.x_start_m <= x_m < self.x_end_m


class Regions:
    """The operator's regions, checked: ids unique and not the default's, each stretch
    non-empty, none overlapping another on its road, and no gap on a road declared
    ``contiguous`` (from its first stretch's start to its last's end)."""

    def __init__(self, regions: Sequence[Region] = (), contiguous: Iterable[str] = ()) -> None:
        self.regions = tuple(sorted(regions, key=lambda r: (r.road, r.x_start_m)))
        self.contiguous = frozenset(contiguous)
        _check(self.regions, self.contiguous)

    def locate(self, road: str, x_m: float) -> str:
        """The region of a position (the default one where none is declared)."""
        for region in self.regions:
            if region.holds(road, x_m):
                return region.region_id
        return DEFAULT_REGION

    def ids(self) -> list[str]:
        return [DEFAULT_REGION, *(r.region_id for r in self.regions)]


def _check(regions: Sequence[Region], contiguous: frozenset[str]) -> None:
    seen: set[str] = set()
    for region in regions:
        if region.region_id == DEFAULT_REGION or region.region_id in seen:
            raise RegionError(f"region {region.region_id!r}: the id is taken")
        seen.add(region.region_id)
        if not (math.isfinite(region.x_start_m) and region.x_start_m < region.x_end_m):
            raise RegionError(
                f"region {region.region_id!r}: x_start_m must be finite and below x_end_m"
            )
    roads = {r.road for r in regions}
    for road in sorted(contiguous - roads):
        raise RegionError(f"road {road!r} is declared contiguous but has no region")
    for road in sorted(roads):
        stretches = [r for r in regions if r.road == road]
        for before, after in zip(stretches, stretches[1:], strict=False):
            if after.x_start_m < before.x_end_m:
                raise RegionError(
                    f"regions {before.region_id!r} and {after.region_id!r} overlap on road "
                    f"{road!r} ([{after.x_start_m:g}, {before.x_end_m:g}))"
                )
            if road in contiguous and after.x_start_m > before.x_end_m:
                raise RegionError(
                    f"road {road!r} is contiguous but no region holds "
                    f"[{before.x_end_m:g}, {after.x_start_m:g})"
                )


def merged(
    measured: Iterable[tuple[str, Mapping[str, float]]],
) -> dict[str, tuple[str, float]]:
    """Each agent measured at an instant once: (who measured it, its M), from the
    compliance each maneuver ticked there measured of the agents it averages (``(maneuver
    id, {agent: M})`` each); an agent measured by two counts once, with its lower M. In
    the order first measured (so that eq. 1's sum over one maneuver adds in that
    maneuver's own order, bit for bit)."""
    agents: dict[str, tuple[str, float]] = {}
    for source, one in measured:
        for agent, m in one.items():
            if agent not in agents or m < agents[agent][1]:
                agents[agent] = (source, m)
    return agents


def step(
    cost: float,
    measured: Iterable[Mapping[str, float]],
    alpha: float,
    q_star: float,
) -> tuple[float, list[str]]:
    """Eq. 1 for a region at one instant: (C(k+1), the agents that moved it, sorted), from
    the compliance each maneuver ticked there measured of the agents it averages (one
    mapping per maneuver; ``merged`` says how an agent measured twice counts). With one
    maneuver it is that maneuver's own eq. 1 exactly (``ComplianceController.step``)."""
    agents = merged((str(n), one) for n, one in enumerate(measured))
    values = [m for _, m in agents.values()]
    return global_cost_update(cost, values, alpha, q_star), sorted(agents)
