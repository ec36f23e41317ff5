"""Group commit: the single transfers that concurrent callers make at the same moment
go to the database in one call.

A caller hands its transfer to the ``Combiner`` and waits for its answer. When no call
is in flight, the caller that finds it so becomes the leader: it takes every transfer
waiting at that moment (at most ``MAX_COMBINED``), makes one call for them
(``ledger_apply_each``: each transfer stands alone, in order, as if it had been its own
call) and hands each waiting caller its own result or error; then the next waiting
caller leads. One caller alone is one call of one transfer, as without the combiner,
and waits for nothing; callers that come while a call is in flight wait for it to end,
which is what they would have waited for on the accounts' row locks or the commit's
flush anyway. So the database flushes one commit for many transfers, the way
TigerBeetle's clients batch concurrent requests.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_COMBINED = 64
"""Transfers in one call, at most (what waits beyond goes in the next call)."""
LINGER_S = 0.001
"""How long a leader waits for the callers of the last call to come back, at most,
when that call carried more than one: they were woken together and return one at a
time (a thread at a time holds the interpreter), so the first would otherwise lead a
call of its own alone. A caller alone never waits."""


class _Slot(Generic[T, R]):
    __slots__ = ("done", "error", "item", "result", "taken")

    def __init__(self, item: T) -> None:
        self.item = item
        self.taken = False
        """In a call (its caller waits for that call, it does not lead one)."""
        self.done = False
        self.result: R | None = None
        self.error: BaseException | None = None


class Combiner(Generic[T, R]):
    """Runs ``apply_one(item)`` alone and ``apply_each(items)`` for several at once.

    ``apply_each`` returns, in order, each item's result or the exception that item
    alone raised; an exception it raises itself (the database unreachable, ...) is
    every waiting caller's.
    """

    def __init__(
        self,
        apply_one: Callable[[T], R],
        apply_each: Callable[[Sequence[T]], list[R | BaseException]],
        *,
        max_items: int = MAX_COMBINED,
        max_calls: int = 1,
    ) -> None:
        self._apply_one = apply_one
        self._apply_each = apply_each
        self._max_items = max_items
        self._max_calls = max_calls
        self._cond = threading.Condition()
        self._waiting: list[_Slot[T, R]] = []
        self._in_flight = 0
        self._lingering = False
        self._last = 1
        self.calls = 0
        """Database calls made (a combined call counts once)."""
        self.items = 0
        """Transfers answered."""
        self.largest = 0
        """The most transfers one call carried."""

    def submit(self, item: T) -> R:
        slot: _Slot[T, R] = _Slot(item)
        with self._cond:
            self._waiting.append(slot)
            if self._lingering:
                self._cond.notify_all()
        while True:
            with self._cond:
                while not slot.done and (slot.taken or self._in_flight >= self._max_calls):
                    self._cond.wait()
                if slot.done:
                    return self._answer(slot)
                self._in_flight += 1
                self._linger()
                batch = self._waiting[: self._max_items]
                del self._waiting[: self._max_items]
                for taken in batch:
                    taken.taken = True
            try:
                self._run(batch)
            finally:
                with self._cond:
                    self._in_flight -= 1
                    self.calls += 1
                    self.items += len(batch)
                    self.largest = max(self.largest, len(batch))
                    self._last = len(batch)
                    self._cond.notify_all()

    def _linger(self) -> None:
        """(Holding the lock, as the new leader.) Wait up to ``LINGER_S`` for as many
        callers as the last call carried."""
        if self._last <= 1 or len(self._waiting) >= self._last:
            return
        self._lingering = True
        deadline = time.monotonic() + LINGER_S
        while len(self._waiting) < self._last:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._cond.wait(left)
        self._lingering = False

    def _run(self, batch: list[_Slot[T, R]]) -> None:
        outcomes: list[R | BaseException]
        try:
            if len(batch) == 1:
                outcomes = [self._call_one(batch[0].item)]
            else:
                outcomes = self._apply_each([slot.item for slot in batch])
                assert len(outcomes) == len(batch)
        except BaseException as exc:  # every waiting caller's (re-raised by each)
            outcomes = [exc] * len(batch)
        for slot, outcome in zip(batch, outcomes, strict=True):
            if isinstance(outcome, BaseException):
                slot.error = outcome
            else:
                slot.result = outcome
            slot.done = True

    def _call_one(self, item: T) -> R | BaseException:
        try:
            return self._apply_one(item)
        except Exception as exc:
            return exc

    @staticmethod
    def _answer(slot: _Slot[T, R]) -> R:
        if slot.error is not None:
            raise slot.error
        assert slot.result is not None
        return slot.result
