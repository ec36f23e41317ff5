"""Regions of road as the operator and auditors read them: each region and its C(k)
history (``GET /v1/regions``, ``GET /v1/regions/{id}/costs``)."""

from __future__ import annotations

from wire.base import Output


class RegionRead(Output):
    """A region of road and where its C(k) stands (docs/service.md, "Regions of road")."""

    region_id: str
    road: str | None
    """None for the default region (every position no declared region holds)."""
    x_start_m: float | None
    x_end_m: float | None
    """Exclusive; None: open at its far end (and for the default region)."""
    global_cost: float | None
    """C after the region's last closed instant (None: none closed yet)."""
    closed_instants: int
    """How many instants of the region are closed (its history's rows)."""


class MoverRead(Output):
    """An agent whose M_j(k) moved its region's C at an instant."""

    agent_id: str
    maneuver_id: str
    compliance: float


class RegionCostRead(Output):
    """One closed instant of a region: C(k) in force at t_k and C(k+1) after it (eq. 1
    over every agent measured there at t_k)."""

    seq: int
    """Pass the last as ``after`` for the next page."""
    time_s: float
    cost_before: float
    cost_after: float
    movers: list[MoverRead]
    closed_by: str
    """The maneuver whose tick closed the instant."""
