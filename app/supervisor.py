"""The service's background parts under one supervisor: the push relay, the report writer,
the housekeeping, the SP's wall clock and the collector's watch are started in one order
and stopped in the reverse one, and a part whose loop ended with an error is reported
(logged once, and ``/readyz`` says which) instead of dying unseen.

Every part runs its loops as tasks of a ``Loops`` of its own (spawned at its start,
cancelled and awaited at its stop); the supervisor reads their failures from there.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Protocol

log = logging.getLogger("app")


class Loops:
    """The tasks of one background part: spawned on the running loop, cancelled and
    awaited together; a task that ends with an error is logged as it ends."""

    def __init__(self, part: str) -> None:
        self.part = part
        self._tasks: list[asyncio.Task[None]] = []

    def spawn(self, loop: Coroutine[Any, Any, None], transient: bool = False) -> asyncio.Task[None]:
        """``transient``: let go once it ended without an error (a batcher's worker, which
        ends whenever nothing waits); a task that failed is always kept (``failures``)."""
        name = f"{self.part}: {getattr(loop, '__name__', 'loop')}"
        task = asyncio.get_running_loop().create_task(loop, name=name)
        task.add_done_callback(lambda done: self._ended(done, transient))
        self._tasks.append(task)
        return task

    def _ended(self, task: asyncio.Task[None], transient: bool) -> None:
        if not task.cancelled() and task.exception() is not None:
            log.error("%s ended with an error", task.get_name(), exc_info=task.exception())
        elif transient and task in self._tasks:
            self._tasks.remove(task)

    @property
    def running(self) -> bool:
        return any(not task.done() for task in self._tasks)

    def first(self) -> asyncio.Task[None] | None:
        return self._tasks[0] if self._tasks else None

    def failures(self) -> list[BaseException]:
        return [
            exc
            for task in self._tasks
            if task.done() and not task.cancelled() and (exc := task.exception()) is not None
        ]

    async def cancel(self) -> None:
        """Cancel every task and wait for each to end (its ``finally`` blocks run)."""
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


class Background(Protocol):
    loops: Loops

    def start(self) -> None: ...

    async def stop(self) -> None: ...


@dataclass
class Hooks:
    """A part with no loop of its own: what to call at start and at stop."""

    on_start: Callable[[], None]
    on_stop: Callable[[], None]
    loops: Loops = field(default_factory=lambda: Loops("hooks"))

    def start(self) -> None:
        self.on_start()

    async def stop(self) -> None:
        self.on_stop()


class Supervisor:
    """Starts the parts in the order they were added and stops them in the reverse one
    (a part that fails to stop is logged and the others are still stopped)."""

    def __init__(self) -> None:
        self._parts: list[tuple[str, Background]] = []
        self._started: list[tuple[str, Background]] = []

    def add(self, name: str, part: Background) -> None:
        self._parts.append((name, part))

    def start(self) -> None:
        """Start every part; one that raises leaves the ones before it started (``stop``
        stops them)."""
        for name, part in self._parts:
            part.start()
            self._started.append((name, part))

    async def stop(self) -> None:
        """Stop the parts started, the last first; the supervisor then holds none (a
        service started again builds its parts again)."""
        self._parts = []
        while self._started:
            name, part = self._started.pop()
            try:
                await part.stop()
            except Exception:  # noqa: BLE001 - the other parts are stopped all the same
                log.exception("stopping the %s failed", name)

    def failed(self) -> dict[str, str]:
        """The parts with a loop that ended with an error, and the first error of each."""
        return {
            name: repr(failures[0])
            for name, part in self._started
            if (failures := part.loops.failures())
        }
