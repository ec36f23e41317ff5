"""Pushes across replicas: the replica that ticks a maneuver tells the others through
PostgreSQL's LISTEN/NOTIFY; each one that holds a participant's stream reads the stored
tick and pushes it (``app.push.Hub``) as if it had ticked it itself.

A notification (``Note``) names the tick, it does not carry it: the replica, the maneuver,
k, C, U, the participants, when it was sent, why the maneuver ended (or null), a few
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
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field, ValidationError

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


class Note(BaseModel):
    """One notification: a tick of a maneuver (or its end), by the replica that made it.
    On the channel its fields go by one letter each (the aliases), to stay far under
    NOTIFY's payload limit; ``parse`` refuses a payload that is not one."""

    model_config = ConfigDict(frozen=True, populate_by_name=True, extra="ignore")

    origin: str = Field(validation_alias="o", serialization_alias="o")
    """The replica that ticked."""
    maneuver_id: str = Field(validation_alias="m", serialization_alias="m")
    k: int = Field(validation_alias="k", serialization_alias="k")
    cav_id: str = Field(validation_alias="c", serialization_alias="c")
    obstacle_id: str = Field(validation_alias="u", serialization_alias="u")
    participants: list[str] | None = Field(validation_alias="p", serialization_alias="p")
    """None: too many for the payload; the receiver reads the maneuver instead."""
    sent_s: float = Field(validation_alias="t", serialization_alias="t")
    """When it was sent (seconds since the epoch, the sender's clock)."""
    ended: str | None = Field(validation_alias="e", serialization_alias="e")
    """Why the maneuver ended; None for a tick."""
    phase: str = Field(validation_alias="f", serialization_alias="f")

    @classmethod
    def of(
        cls, origin: str, maneuver: ManeuverRecord, k: int, reason: str | None, now: float
    ) -> Note:
        return cls(
            origin=origin,
            maneuver_id=maneuver.maneuver_id,
            k=k,
            cav_id=maneuver.cav_id,
            obstacle_id=maneuver.obstacle_id,
            participants=list(maneuver.participants),
            sent_s=now,
            ended=reason,
            phase=maneuver.phase,
        )

    def payload(self) -> str:
        """The notification's text, its participants left out past ``NOTIFY_MAX_BYTES``."""
        text = self.model_dump_json(by_alias=True)
        if len(text.encode()) > NOTIFY_MAX_BYTES:
            text = self.model_copy(update={"participants": None}).model_dump_json(by_alias=True)
        return text

    @classmethod
    def parse(cls, payload: str) -> Note | None:
        try:
            return cls.model_validate_json(payload)
        except ValidationError:
            return None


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
        self._inbox: asyncio.Queue[Note] = asyncio.Queue(QUEUE_NOTES)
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
        self._send(Note.of(self.origin, maneuver, record.k, None, time.time()).payload())

    def ended(self, maneuver: ManeuverRecord, reason: str) -> None:
        self._send(Note.of(self.origin, maneuver, maneuver.next_k, reason, time.time()).payload())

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
        note = Note.parse(payload)
        if note is None:
            log.warning("push relay: a notification that is not one: %.80r", payload)
            return
        if note.origin != self.origin:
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

    async def _deliver(self, batch: list[Note]) -> None:
        self.metrics.relayed.labels("received").inc(len(batch))
        latest: dict[str, Note] = {}
        for note in batch:  # the newest per maneuver; an end is never passed over
            kept = latest.get(note.maneuver_id)
            if kept is None or kept.ended is None:
                latest[note.maneuver_id] = note
        wanted = [n for n in latest.values() if self._wanted(n)]
        if not wanted:
            return
        found = await run_in_threadpool(self._read, wanted)
        for note, maneuver, record in found:
            self.metrics.relay_delay.observe(max(0.0, time.time() - note.sent_s))
            if note.ended is not None:
                self.hub.ended(maneuver, note.ended)
            elif record is not None:
                self.hub.ticked(maneuver, record, None)

    def _wanted(self, note: Note) -> bool:
        participants = note.participants
        if participants is None:
            return True
        self.hub.wake(note.maneuver_id)  # a long poll here reads the tick itself
        return self.hub.watched or self.hub.has_subscribers(participants)

    def _read(self, notes: list[Note]) -> list[tuple[Note, ManeuverRecord, TickRecord | None]]:
        """The notified ticks as stored (a worker thread)."""
        found = []
        for note in notes:
            if note.participants is None:
                maneuver = self.registry.maneuvers.get(note.maneuver_id)
            else:
                next_k = note.k + (1 if note.ended is None else 0)
                maneuver = ManeuverRecord(
                    note.maneuver_id,
                    note.cav_id,
                    note.obstacle_id,
                    None,
                    list(note.participants),
                    note.phase,
                    next_k,
                    0,
                    {},
                    {},
                )
            record = None
            if note.ended is None:
                stored = self.registry.maneuvers.tick(note.maneuver_id, note.k)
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
