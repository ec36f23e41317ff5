"""A maneuver and its ticks as the registry keeps them.

The snapshot and the tick record are JSON documents the registry stores and returns as
they were given: their types are the planner's (``planner.snapshot``,
``planner.record.TickRecord``), which the registry does not import.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from db.unit import Part


@dataclass(frozen=True)
class ManeuverRecord:
    maneuver_id: str
    cav_id: str
    obstacle_id: str
    period_id: str | None
    participants: list[str]
    phase: str
    next_k: int
    """The k of the next tick (0 before the first)."""
    version: int
    """Counts the stored ticks: a writer that read an older version lost a race."""
    snapshot: dict[str, Any]
    config: dict[str, Any]
    ended_reason: str | None = None
    updated_at_us: int = 0
    clock: str = "stepped"
    trips: dict[str, str] | None = None
    """Each measured human driver's own trip (its period), when the maneuver assesses
    its drivers in their own trips; None: all in ``period_id`` (or nowhere)."""
    region_id: str = "default"
    """The region of road C was in at t_0; the maneuver keeps it to its end."""
    region_cost: bool = False
    """Whether its ticks read the region's C (else it keeps a C of its own)."""


@dataclass(frozen=True)
class StoredTick:
    maneuver_id: str
    k: int
    time_s: float
    phase: str
    lateral_go: bool
    record_json: str
    """The JSON text of the tick's record (``planner.record.TickRecord``), as stored."""

    @functools.cached_property
    def record(self) -> dict[str, Any]:
        """The tick's record as a JSON document (``TickRecord.from_dict`` reads it),
        decoded once, when asked."""
        document: dict[str, Any] = json.loads(self.record_json)
        return document


@dataclass(frozen=True)
class ScheduledManeuver:
    """What the SP's clock needs of a wall maneuver to know when it is due."""

    maneuver_id: str
    next_k: int
    start_s: float
    config: dict[str, Any]


@dataclass(frozen=True)
class TickSave:
    """One maneuver's tick to save (``ManeuverStore.save_ticks``): the tick, the process's
    new snapshot (``snapshot_json``: its JSON text, when the caller encoded it already),
    the participants when S(t) changed and the trips of drivers who joined; ``carrying``:
    the part of another store the tick takes (``db.unit``: the ledger's assessment of it),
    made from the maneuver as saved, which commits with the tick or not at all."""

    maneuver: ManeuverRecord
    snapshot: dict[str, Any]
    tick: StoredTick
    participants: Sequence[str] | None = None
    trips: dict[str, str] | None = None
    snapshot_json: str | None = None
    carrying: Callable[[ManeuverRecord], Part[Any] | None] | None = None
