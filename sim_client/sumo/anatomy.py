"""The anatomy of a lane change: why each maneuver ended as it did, and each CAV's way
from its first request to its lane change.

A maneuver's cause is typed at its source: a failed maneuver's is the planner's own
verdict on its last tick (``planner.record.Blocker``: which constraint kept C from
starting its lateral move when T came); a maneuver that ended otherwise says why the
bridge or the service ended it (``EndCause``). A CAV that was in no maneuver when it
reached the lane drop says what kept it from asking (``Waiting``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from planner.record import Blocker, TickRecord


class EndCause(StrEnum):
    """Why a maneuver ended, when not on the planner's verdict."""

    COMPLETED = "completed"
    PARTICIPANT_LEFT = "participant_left"
    """A participant left the road (its route's end, or SUMO removed it)."""
    RUN_ENDED = "run_ended"
    TICKS_REFUSED = "ticks_refused"
    """Its ticks were refused too often in a row (a report that never came)."""
    SERVICE_ENDED = "service_ended"
    """The service ended it (its answer to a tick was an error)."""
    REFUSED = "refused"
    """The SP refused the request."""
    LANE_END_REACHED = "lane_end_reached"
    """C was still in the slow lane near the lane drop and was handed to LC2013."""
    UNKNOWN = "unknown"
    """A failed maneuver whose last tick carries no verdict (a record of an older SP)."""


class Waiting(StrEnum):
    """Why a CAV in the slow lane did not ask for a lane change at a step."""

    NO_U = "no_u"
    """Nothing the SP knows as a slow vehicle ahead (no truck, no lane end as U)."""
    U_HELD = "u_held"
    """Its U takes part in another maneuver."""
    WINDOW_HELD = "window_held"
    """A fast-lane vehicle in its window takes part in another maneuver."""
    RETRY_WAIT = "retry_wait"
    """Its last request failed or was refused a moment ago: it waits to ask again."""
    CANNOT_MERGE = "cannot_merge"
    """No fast lane beside it (an on-ramp's ramp), or between lanes."""
    FAST_LANE_SLOWER = "fast_lane_slower"
    """(``zipper_m``) The fast lane beside it moves slower than its own lane, with the
    lane end still far: it keeps its lane."""


def blockers_of(records: list[TickRecord]) -> Counter[Blocker]:
    """How many of a maneuver's ticks each verdict of the planner held C back."""
    return Counter(r.blocker for r in records if r.blocker is not None)


def cause_of_failure(records: list[TickRecord]) -> str:
    """A failed maneuver's cause: the planner's verdict on most of its ticks (of two as
    frequent, the later one)."""
    counts = blockers_of(records)
    if not counts:
        return EndCause.UNKNOWN.value
    last_seen = {r.blocker: r.k for r in records if r.blocker is not None}
    return max(counts, key=lambda b: (counts[b], last_seen[b])).value


@dataclass
class CavLaneChange:
    """One CAV's way to the fast lane: its first request, how often it asked, and when (and
    how) it changed lanes."""

    cav: str
    first_request_s: float | None = None
    attempts: int = 0
    changed_s: float | None = None
    """t^l on the road's clock of the maneuver that completed."""
    released_s: float | None = None
    """When it was handed to LC2013 at the lane drop."""
    last_cause: str = ""
    """The cause of its last maneuver that did not complete."""
    waiting: str = ""
    """Why it was not asking when it was released (``Waiting``)."""

    @property
    def outcome(self) -> str:
        if self.changed_s is not None:
            return "changed_by_sp"
        if self.released_s is not None:
            return "released_at_lane_end"
        return "no_change" if self.attempts else "never_asked"

    @property
    def request_to_change_s(self) -> float | None:
        if self.changed_s is None or self.first_request_s is None:
            return None
        return round(self.changed_s - self.first_request_s, 6)


@dataclass
class Anatomy:
    """Every CAV's lane change and every maneuver's cause, over one run."""

    cavs: dict[str, CavLaneChange]
    maneuver_causes: Counter[str]
    humans: dict[str, CavLaneChange] = field(default_factory=dict)
    """The human drivers advised as C (``advise_humans``), apart from the CAVs."""

    @classmethod
    def empty(cls) -> Anatomy:
        return cls({}, Counter())

    def cav(self, cav_id: str) -> CavLaneChange:
        if cav_id in self.humans:
            return self.humans[cav_id]
        return self.cavs.setdefault(cav_id, CavLaneChange(cav_id))

    def requested(self, cav_id: str, t: float, human: bool = False) -> None:
        if human:
            self.humans.setdefault(cav_id, CavLaneChange(cav_id))
        entry = self.cav(cav_id)
        entry.attempts += 1
        if entry.first_request_s is None:
            entry.first_request_s = t

    def ended(self, cav_id: str, cause: str, t_lateral_s: float | None) -> None:
        """A maneuver of ``cav_id`` ended for ``cause``; ``t_lateral_s`` is t^l on the road's
        clock when it completed."""
        self.maneuver_causes[cause] += 1
        entry = self.cav(cav_id)
        if cause == EndCause.COMPLETED and t_lateral_s is not None:
            entry.changed_s = t_lateral_s
        else:
            entry.last_cause = cause

    def refused(self, cav_id: str) -> None:
        self.maneuver_causes[EndCause.REFUSED.value] += 1
        self.cav(cav_id).last_cause = EndCause.REFUSED.value

    def released(self, cav_id: str, t: float, waiting: str) -> None:
        entry = self.cav(cav_id)
        entry.released_s, entry.waiting = t, waiting

    def summary(self) -> dict[str, Any]:
        asked = [c for c in self.cavs.values() if c.attempts]
        changed = [c for c in asked if c.changed_s is not None]
        waits = [c.request_to_change_s for c in changed if c.request_to_change_s is not None]
        released = Counter(
            f"{c.waiting or 'in_maneuver'}" for c in self.cavs.values() if c.released_s is not None
        )
        return {
            "lane_change_requests": len(asked),
            "lane_changes_by_sp": len(changed),
            "lane_changes_completed_share": round(len(changed) / len(asked), 4) if asked else None,
            "request_to_change_s_p50": _percentile(waits, 50),
            "request_to_change_s_p95": _percentile(waits, 95),
            "maneuver_causes": dict(sorted(self.maneuver_causes.items())),
            "released_at_lane_end_while": dict(sorted(released.items())),
            "human_lane_change_requests": sum(1 for h in self.humans.values() if h.attempts),
            "human_lane_changes_by_sp": sum(
                1 for h in self.humans.values() if h.changed_s is not None
            ),
        }


def _percentile(values: list[float], q: float) -> float | None:
    return None if not values else round(float(np.percentile(values, q)), 3)
