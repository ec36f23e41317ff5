"""The runtime's time, injected as one: the wall clock, the monotonic clock and the sleep
of the service's background parts.

Production uses the system's (``SYSTEM``); a test gives a part a ``Timing`` whose three
are one virtual clock that the test advances (``tests/virtual_time.py``), so that nothing
waits on the wall clock to see a batch written or a stalled loop measured.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Timing:
    now: Callable[[], float] = time.time
    """Seconds since the epoch (what reports' times and the road's clock are read on)."""
    monotonic: Callable[[], float] = time.monotonic
    """Seconds on a clock that never steps (how late a loop ran)."""
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep


SYSTEM = Timing()
