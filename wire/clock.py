"""The road's clock: what a wall-clock maneuver's times are counted in.

A Social Planner that ticks by itself (a ``wall`` maneuver) and the vehicles it serves
share one clock, as V2X stations do (their messages carry GNSS-disciplined timestamps):
seconds since the ETSI ITS epoch, 2004-01-01T00:00:00Z (``TimestampIts``), counted from
UTC here (the leap seconds since 2004 are not added, so this is UTC, not TAI). Times on
the wire stay below 10^9 s (until 2035).
"""

from __future__ import annotations

import time
from enum import StrEnum

ITS_EPOCH_UNIX_S = 1_072_915_200.0
"""2004-01-01T00:00:00Z in Unix seconds."""


def road_time_s(unix_s: float | None = None) -> float:
    """Seconds since the ITS epoch, now (or at the Unix time given)."""
    return (time.time() if unix_s is None else unix_s) - ITS_EPOCH_UNIX_S


class ClockMode(StrEnum):
    STEPPED = "stepped"
    """A client asks for each t_k (reproduction, tests, simulations faster than real
    time)."""
    WALL = "wall"
    """The SP ticks at t_0 + k Delta on the road's clock by itself and pushes the advice."""
