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
from typing import TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Timing:
    now: Callable[[], float] = time.time
    """Seconds since the epoch (what reports' times and the road's clock are read on)."""
    monotonic: Callable[[], float] = time.monotonic
    """Seconds on a clock that never steps (how late a loop ran)."""
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep

    async def wait_for(self, waited: Awaitable[T], timeout_s: float) -> T:
        """``waited``'s result, or ``TimeoutError`` once ``timeout_s`` has passed on this
        clock (``asyncio.wait_for`` on the injected sleep: a virtual clock's timeout comes
        when the test moves time past it, not when the wall clock does)."""
        task = asyncio.ensure_future(waited)
        timer = asyncio.ensure_future(self.sleep(timeout_s))
        try:
            await asyncio.wait((task, timer), return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if task.done():
            return task.result()
        task.cancel()
        raise TimeoutError


SYSTEM = Timing()
