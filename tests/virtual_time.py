"""A virtual clock for the runtime's background parts (``app.timing.Timing``): time moves
only when the test advances it, and a sleeper wakes once the clock has passed its
deadline, late by as much as the test let time jump past it."""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
from collections.abc import Awaitable, Callable

from app.timing import Timing

SETTLE_ROUNDS = 20
"""Loop turns given to the woken tasks after each wake-up (they run until they sleep or
wait again)."""


class VirtualTime:
    def __init__(self, now: float = 1_800_000_000.0) -> None:
        self.now = now
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._order = itertools.count()
        self.after_wake: list[Callable[[], Awaitable[None]]] = []
        """What each wake-up waits for before the clock moves on (the work the woken
        tasks handed to threads, say: the wall clock's thread work)."""

    def __call__(self) -> float:
        return self.now

    def timing(self) -> Timing:
        return Timing(now=self, monotonic=self, sleep=self.sleep)

    async def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)
            return
        woken: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        # at least one step of the clock's float: a sleep shorter than half of it (a
        # deadline computed on another clock's rounding) would wake at the same instant
        deadline = max(self.now + seconds, math.nextafter(self.now, math.inf))
        heapq.heappush(self._sleepers, (deadline, next(self._order), woken))
        await woken

    def jump(self, seconds: float) -> None:
        """Time passes and nobody wakes: the event loop was blocked meanwhile."""
        self.now += seconds

    async def advance(self, seconds: float) -> None:
        """Move the clock on by ``seconds``, waking each sleeper at its deadline in turn
        (or at once, late, if a jump already took the clock past it)."""
        until = self.now + seconds
        await settle()
        while self._sleepers and self._sleepers[0][0] <= until:
            self.now = max(self.now, self._sleepers[0][0])
            while self._sleepers and self._sleepers[0][0] <= self.now:  # one loop turn's
                _, _, woken = heapq.heappop(self._sleepers)
                if not woken.done():
                    woken.set_result(None)
            await self._settled()
        self.now = max(self.now, until)
        await self._settled()

    async def _settled(self) -> None:
        await settle()
        for wait in self.after_wake:
            await wait()
            await settle()


async def settle() -> None:
    for _ in range(SETTLE_ROUNDS):
        await asyncio.sleep(0)
