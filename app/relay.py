"""Pushes across replicas: the replica that ticks a maneuver tells the others through
PostgreSQL's LISTEN/NOTIFY; each one that holds a participant's stream reads the stored
tick and pushes it (``app.push.Hub``) as if it had ticked it itself.

A notification names the tick, it does not carry it: ``{"o": replica, "m": maneuver,
"k": k, "c": C, "u": U, "p": participants, "t": when, "e": why it ended or null}``, a few
hundred bytes (NOTIFY takes 8000; a tick record with its references takes several
thousand, and a replica with no participant's stream open needs none of it). A replica
reads only the ticks one of its streams (or a live viewer, ``app.live``) waits for, a
whole batch of notifications in one worker-thread call, and only the latest tick per
maneuver (advice is a state: a stream that lags loses the older frames, as the hub's own
queues do).

Notifications are sent in batches, one transaction each, with ``synchronous_commit`` off
for that transaction only: a notification lost in a database crash costs a push, never a
tick (the next tick pushes the newest advice; a reconnecting stream gets it at once).
Both sessions reconnect by themselves; while the listening one is down, the replica is
not ready (``/readyz``): its streams would miss the other replicas' ticks.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi.concurrency import run_in_threadpool

from app.metrics import Metrics
from app.push import Hub
from app.supervisor import Loops
from planner.record import TickRecord
from registry import ManeuverRecord, Registry

log = logging.getLogger("app")

CHANNEL = "sp_ticks"
NOTIFY_MAX_BYTES = 7_900
"""PostgreSQL's limit is 8000 bytes; past this the participants are left out (and read)."""
QUEUE_NOTES = 10_000
"""Notifications waiting to be sent or delivered; past it new ones are dropped (counted)."""
BATCH_NOTES = 500

Publish = Callable[[Callable[[], Awaitable[list[str]]], Callable[[int], None]], Awaitable[None]]
"""``db.replicas.publish_forever`` on the channel: NOTIFY the batches it is given."""
Listen = Callable[[Callable[[str], None], Callable[[bool], None]], Awaitable[None]]
"""``db.replicas.listen_forever`` on the channel: hand over each payload."""


def note_of(origin: str, maneuver: ManeuverRecord, k: int, reason: str | None, now: float) -> str:
    note: dict[str, Any] = {
        "o": origin,
        "m": maneuver.maneuver_id,
        "k": k,
        "c": maneuver.cav_id,
        "u": maneuver.obstacle_id,
        "p": list(maneuver.participants),
        "t": now,
        "e": reason,
        "f": maneuver.phase,
    }
    text = json.dumps(note, separators=(",", ":"))
    if len(text.encode()) > NOTIFY_MAX_BYTES:
        note["p"] = None  # the receiver reads the maneuver instead
        text = json.dumps(note, separators=(",", ":"))
    return text


class Relay:
    """A listener of the maneuvers (``ticked``/``ended`` from the tick threads) that
    publishes, and a subscriber of the channel that delivers to this replica's hub."""

    def __init__(
        self,
        publish: Publish,
        listen: Listen,
        origin: str,
        hub: Hub,
        registry: Registry,
        metrics: Metrics,
    ) -> None:
        self.publish, self.listen, self.origin = publish, listen, origin
        self.hub, self.registry, self.metrics = hub, registry, metrics
        self.listening = False
        self.dropped = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outbox: asyncio.Queue[str] = asyncio.Queue(QUEUE_NOTES)
        self._inbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue(QUEUE_NOTES)
        self.loops = Loops("push relay")

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self.loops.spawn(self._publishing())
        self.loops.spawn(self._listening())
        self.loops.spawn(self._delivering())

    async def stop(self) -> None:
        await self.loops.cancel()

    # -- from the ticks' threads --------------------------------------------------------

    def ticked(self, maneuver: ManeuverRecord, record: TickRecord, started: float) -> None:
        self._send(note_of(self.origin, maneuver, record.k, None, time.time()))

    def ended(self, maneuver: ManeuverRecord, reason: str) -> None:
        self._send(note_of(self.origin, maneuver, maneuver.next_k, reason, time.time()))

    def _send(self, text: str) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._queue, self._outbox, text)
        except RuntimeError:  # the loop closed meanwhile (shutting down)
            return

    def _queue(self, queue: asyncio.Queue[Any], item: Any) -> None:
        try:
            queue.put_nowait(item)
        except asyncio.QueueFull:
            self.dropped += 1

    # -- on the event loop --------------------------------------------------------------

    async def _publishing(self) -> None:
        await self.publish(lambda: _batch(self._outbox), self.metrics.relayed.labels("sent").inc)

    async def _listening(self) -> None:
        await self.listen(self._received, self._listening_now)

    def _received(self, payload: str) -> None:
        try:
            note = json.loads(payload)
        except ValueError:
            log.warning("push relay: a notification that is not JSON: %.80r", payload)
            return
        if isinstance(note, dict) and note.get("o") != self.origin:
            self._queue(self._inbox, note)

    def _listening_now(self, up: bool) -> None:
        self.listening = up

    async def _delivering(self) -> None:
        while True:
            batch = await _batch(self._inbox)
            try:
                await self._deliver(batch)
            except Exception:  # noqa: BLE001 - one bad batch must not stop the relay
                log.exception("push relay: delivering %d notifications failed", len(batch))

    async def _deliver(self, batch: list[dict[str, Any]]) -> None:
        self.metrics.relayed.labels("received").inc(len(batch))
        latest: dict[str, dict[str, Any]] = {}
        for note in batch:  # the newest per maneuver; an end is never passed over
            kept = latest.get(note["m"])
            if kept is None or kept["e"] is None:
                latest[note["m"]] = note
        wanted = [n for n in latest.values() if self._wanted(n)]
        if not wanted:
            return
        found = await run_in_threadpool(self._read, wanted)
        for note, maneuver, record in found:
            self.metrics.relay_delay.observe(max(0.0, time.time() - float(note["t"])))
            if note["e"] is not None:
                self.hub.ended(maneuver, str(note["e"]))
            elif record is not None:
                self.hub.ticked(maneuver, record, None)

    def _wanted(self, note: dict[str, Any]) -> bool:
        participants = note["p"]
        if participants is None:
            return True
        self.hub.wake(note["m"])  # a long poll here reads the tick itself
        return self.hub.watched or self.hub.has_subscribers(participants)

    def _read(
        self, notes: list[dict[str, Any]]
    ) -> list[tuple[dict[str, Any], ManeuverRecord, TickRecord | None]]:
        """The notified ticks as stored (a worker thread)."""
        found = []
        for note in notes:
            if note["p"] is None:
                maneuver = self.registry.maneuvers.get(note["m"])
            else:
                next_k = int(note["k"]) + (1 if note["e"] is None else 0)
                maneuver = ManeuverRecord(
                    note["m"],
                    note["c"],
                    note["u"],
                    None,
                    list(note["p"]),
                    note["f"],
                    next_k,
                    0,
                    {},
                    {},
                )
            record = None
            if note["e"] is None:
                stored = self.registry.maneuvers.tick(note["m"], int(note["k"]))
                if stored is None:
                    continue  # not visible yet is impossible after its commit: skip
                record = TickRecord.from_dict(stored.record)
            found.append((note, maneuver, record))
        return found


async def _batch(queue: asyncio.Queue[Any]) -> list[Any]:
    """At least one item (waiting for it), and whatever else is queued, up to a batch."""
    batch = [await queue.get()]
    while not queue.empty() and len(batch) < BATCH_NOTES:
        batch.append(queue.get_nowait())
    return batch
