"""The clock every replica agrees on: the database's.

Several replicas on one PostgreSQL decide from their clocks when a wall maneuver's next
tick t_k has come and whose lease is overdue; a replica whose own clock runs ahead would
tick before t_k, one behind would never take a lease while the others live. So each one
reads the database's clock (``clock_timestamp()``) on its lease session at every wake-up
of its wall clock (one round trip per Delta) and keeps the offset, as NTP does: the
database's reading against the middle of the round trip, good to half of it. The wall
clock's instants, the leases' lateness and the deposition's deadlines are this clock:
the replica's own plus that offset.

The rest of a replica (the reports' clock checks, the periods' deadlines) reads its own
clock, so a replica whose offset exceeds ``clock_skew_max_s`` (beyond the round trip's
uncertainty) is **skewed**: it gives back every lease and takes none, refuses to start
wall maneuvers, and says so on /readyz and in /metrics until it is back within the bound.
One that has no fresh reading (its lease session is down, or it was paused) holds no
lease either: the session's locks are gone or going. With SQLite (one process) there is
no other clock to agree with: the process's own is the agreed one.

>>> agreed = AgreedClock(time.time, bound_s=0.1, source=database_clock_s)  # doctest: +SKIP
>>> agreed.sync(); agreed.now(), agreed.skewed  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from app.errors import ClockSkewed, Conflict
from wire.clock import road_time_s

log = logging.getLogger("app")

KEEP_SAMPLES = 8
"""Readings kept: the freshest of them with a short round trip is the one used."""
DELAY_SLACK_S = 0.001
"""A reading is as good as the best kept when its round trip is within twice the best's
plus this."""


@dataclass(frozen=True)
class ClockReading:
    """One reading of the database's clock."""

    at_s: float
    """The middle of the round trip, on this replica's clock."""
    offset_s: float
    """The database's clock minus this replica's."""
    delay_s: float
    """The round trip (the reading is good to half of it)."""


class AgreedClock:
    """This replica's clock corrected to the database's (thread-safe enough: a reading
    replaces a tuple; the wall clock alone syncs)."""

    def __init__(
        self,
        local: Callable[[], float] = time.time,
        bound_s: float = 0.1,
        source: Callable[[], float | None] | None = None,
        stale_after_s: float = 2.0,
    ) -> None:
        self.local, self.bound_s, self.source = local, bound_s, source
        """``source``: the database's clock now (Unix seconds), None when unreadable; no
        source: the local clock is the agreed one."""
        self.stale_after_s = stale_after_s
        self._samples: deque[ClockReading] = deque(maxlen=KEEP_SAMPLES)
        self._used: ClockReading | None = None
        self._skewed = False

    def sync(self) -> None:
        """Read the database's clock once (one round trip) and keep the reading."""
        if self.source is None:
            return
        before = self.local()
        database_s = self.source()
        after = self.local()
        if database_s is None:
            return
        middle = (before + after) / 2
        self._samples.append(ClockReading(middle, database_s - middle, max(0.0, after - before)))
        best = min(s.delay_s for s in self._samples)
        good = [s for s in self._samples if s.delay_s <= 2 * best + DELAY_SLACK_S]
        self._used = good[-1]
        self._note_skew()

    def _note_skew(self) -> None:
        skewed = self.measured_skewed
        if skewed != self._skewed:
            if skewed:
                log.warning(
                    "this replica's clock is %+.3f s off the database's (bound %.3f s): "
                    "it holds no lease until it is back within",
                    -self.offset_s,
                    self.bound_s,
                )
            else:
                log.warning(
                    "this replica's clock is back within %.3f s of the database's", self.bound_s
                )
        self._skewed = skewed

    @property
    def offset_s(self) -> float:
        """The database's clock minus this replica's, as last read (0 before any)."""
        return 0.0 if self._used is None else self._used.offset_s

    @property
    def uncertainty_s(self) -> float:
        """How far the agreed clock may be off the database's (half the round trip)."""
        return 0.0 if self._used is None else self._used.delay_s / 2

    def now(self) -> float:
        """The database's clock now, as this replica knows it (Unix seconds)."""
        return self.local() + self.offset_s

    def earliest(self) -> float:
        """The earliest the database's clock can read now: nothing is started before an
        instant by the agreed clock unless this has passed it."""
        return self.now() - self.uncertainty_s

    @property
    def measured_skewed(self) -> bool:
        """The last reading puts this replica's clock off the database's by more than
        the bound, beyond the reading's uncertainty."""
        return abs(self.offset_s) - self.uncertainty_s > self.bound_s

    @property
    def fresh(self) -> bool:
        """Sole, or read within ``stale_after_s``."""
        if self.source is None:
            return True
        used = self._used
        return used is not None and abs(self.local() - used.at_s) <= self.stale_after_s

    @property
    def checked(self) -> bool:
        """The agreed clock may decide ticks and leases: read lately, and within the
        bound."""
        return self.fresh and not self.measured_skewed


def wall_start(agreed: AgreedClock, reported_s: float, delta_s: float, skew_max_s: float) -> float:
    """t_0 of a wall maneuver: C's latest report on the road's Delta grid, at or before
    the agreed clock's now (its tick at t_0 runs at once: never before t_0). Refused when
    C's clock is off the road's by more than ``skew_max_s`` (it could never be ticked on
    time), and on a replica whose own clock is unchecked."""
    if not agreed.checked:
        raise ClockSkewed(
            "this replica's clock is off the database's: it starts no wall maneuver now"
        )
    now = road_time_s(agreed.earliest())
    skew = reported_s - now
    if abs(skew) > skew_max_s:
        raise Conflict(
            f"C's latest report is {skew:+.3f} s from the road's clock (seconds since "
            f"2004-01-01 UTC, now {now:.3f}): a wall maneuver needs the vehicles on "
            "the road's clock (or ask for clock = stepped)"
        )
    return math.floor(min(reported_s, now) / delta_s + 1e-6) * delta_s
