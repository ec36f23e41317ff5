"""Pushed advice: after every tick, each participant's advice goes to its open streams
(WebSocket, Server-Sent Events) and wakes its long polls, without the vehicle asking.

Ticks run in worker threads; the hub hands their frames to the event loop
(``call_soon_threadsafe``), where every subscriber has a small queue. A subscriber that
cannot keep up loses its oldest frames, never the newest: advice is a state, and only
the latest one matters. The hub also measures each tick's delivery: from the tick's
start to the moment the last participant's stream has sent its frame.

A push never goes backwards: each stream's k per maneuver only grows. A tick can reach
a replica after a newer one of the same maneuver (a replica paused past its lease
notifies, when it resumes, the tick it stored before the pause; a notification travels
on another session than the tick's), so the hub remembers the newest k it pushed per
maneuver and each subscription the newest k it was given (and of which kinds); an older
tick is dropped, counted (``sp_pushes_dropped_total``) and logged, a repeated one dropped.

The operator's live stream (``app.live.LiveFeed``) is one more receiver of the hub: while
anyone watches, every tick and every end goes to it as well, on the event loop.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

from app.metrics import Metrics
from app.sp.views import Advice
from planner.record import Phase, TickRecord
from registry import ManeuverRecord
from wire.schemas import AdviceRead, PushedAdvice, PushedEnded, PushedTick, Role

log = logging.getLogger("app")

QUEUE_FRAMES = 8
"""Frames a subscriber may have waiting; past it the oldest is dropped."""
REMEMBERED_MANEUVERS = 10_000
"""Maneuvers whose newest pushed k the hub remembers (the oldest forgotten first)."""
REMEMBERED_PER_STREAM = 64
"""Maneuvers whose newest k a subscription remembers."""


def _remember(table: OrderedDict[str, Any], key: str, value: Any, limit: int) -> None:
    table[key] = value
    table.move_to_end(key)
    while len(table) > limit:
        table.popitem(last=False)


def advice_read(advice: Advice) -> AdviceRead:
    return AdviceRead(**_advice_fields(advice))


def pushed_advice(advice: Advice) -> PushedAdvice:
    """The advice as its pushed frame, built in one step."""
    return PushedAdvice(**_advice_fields(advice))


def _advice_fields(advice: Advice) -> dict[str, Any]:
    record = advice.record
    return dict(
        maneuver_id=advice.maneuver.maneuver_id,
        station_id=advice.vehicle_id,
        k=record.k,
        time_s=record.time_s,
        phase=record.phase,
        role=Role(advice.role),
        advised_trajectory=advice.advised_trajectory,
        global_cost=record.costs_in_force.global_cost,
        region_id=record.region_id,
        individual_cost=advice.individual_cost,
        compliance_avg=advice.compliance_avg,
        lateral_go=advice.lateral_go,
        lateral=record.lateral,
        references=record.references,
    )


def advice_of(maneuver: ManeuverRecord, vehicle_id: str, record: TickRecord) -> Advice:
    role = record.role_of(vehicle_id, maneuver.cav_id, maneuver.obstacle_id)
    return Advice(maneuver, vehicle_id, record, role)


@dataclass
class Frame:
    """One pushed message: its JSON text, the maneuver and tick it belongs to, and the
    tick's delivery it counts towards."""

    text: str
    maneuver_id: str
    k: int
    kind: str
    """``advice``, ``tick`` (the whole record, to C) or ``ended``."""
    final: bool
    """The maneuver has ended with this frame."""
    delivery: Delivery | None = None


@dataclass
class Delivery:
    """One tick's pushes: done when every participant with an open stream has sent its
    frame (or dropped it)."""

    started: float
    """``time.perf_counter()`` when the tick started."""
    pending: int
    observe: Callable[[float], None]
    latest_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def sent(self) -> None:
        with self._lock:
            self.pending -= 1
            self.latest_s = time.perf_counter() - self.started
            if self.pending == 0:
                self.observe(self.latest_s)


class Subscription:
    def __init__(self, vehicle_id: str) -> None:
        self.vehicle_id = vehicle_id
        self.queue: asyncio.Queue[Frame] = asyncio.Queue(QUEUE_FRAMES)
        self.dropped = 0
        self._given: OrderedDict[str, tuple[int, frozenset[str]]] = OrderedDict()
        """Per maneuver, the newest k given to this stream and the kinds given at it."""

    def admit(self, maneuver_id: str, k: int, kind: str) -> str | None:
        """Why a frame of tick k must not go to this stream (``older``: it was given a
        newer one; ``repeated``: this one), or None, and then it is counted as given."""
        newest, kinds = self._given.get(maneuver_id, (-1, frozenset()))
        if k < newest:
            return "older"
        if k == newest and kind in kinds:
            return "repeated"
        given = kinds | {kind} if k == newest else frozenset({kind})
        _remember(self._given, maneuver_id, (k, given), REMEMBERED_PER_STREAM)
        return None

    def offer(self, frame: Frame) -> None:
        if self.queue.full():
            stale = self.queue.get_nowait()
            self.dropped += 1
            if stale.delivery is not None:
                stale.delivery.sent()
        self.queue.put_nowait(frame)


def _wall_times(started: float) -> tuple[float, float]:
    """(start, end) on the wall clock of a tick that started at ``started``
    (``time.perf_counter()``) and ends now."""
    now = time.time()
    return now - (time.perf_counter() - started), now


class Watcher(Protocol):
    """Every tick and end of every maneuver, on the event loop (``app.live.LiveFeed``)."""

    @property
    def watched(self) -> bool: ...

    def ticked(
        self, maneuver: ManeuverRecord, record: TickRecord, took: tuple[float, float] | None
    ) -> None:
        """``took``: when the tick started and ended (``time.time()``), for one this
        process made (None: relayed from another replica)."""

    def ended(self, maneuver: ManeuverRecord, reason: str) -> None: ...


class Hub:
    """The subscribers of this process, per vehicle, and the waiters for each maneuver's
    next tick."""

    def __init__(
        self,
        metrics: Metrics,
        loop: asyncio.AbstractEventLoop,
        watcher: Watcher | None = None,
    ) -> None:
        """``loop``: the event loop the subscribers wait on (a tick's thread posts to it);
        ``watcher``: who else sees every tick (the live view)."""
        self.metrics = metrics
        self._loop = loop
        self._subscribers: dict[str, set[Subscription]] = {}
        self._ticked: dict[str, asyncio.Event] = {}
        self._newest: OrderedDict[str, int] = OrderedDict()
        """Per maneuver, the newest k pushed by this hub."""
        self.watcher = watcher

    def subscribe(self, vehicle_id: str) -> Subscription:
        subscription = Subscription(vehicle_id)
        self._subscribers.setdefault(vehicle_id, set()).add(subscription)
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        found = self._subscribers.get(subscription.vehicle_id)
        if found is not None:
            found.discard(subscription)
            if not found:
                del self._subscribers[subscription.vehicle_id]

    def next_tick(self, maneuver_id: str) -> asyncio.Event:
        """An event set when the maneuver next ticks (or ends) in this process: take it
        before reading the latest tick, then wait on it, and no tick slips in between."""
        return self._ticked.setdefault(maneuver_id, asyncio.Event())

    def catch_up(self, subscription: Subscription, maneuver_id: str, k: int, text: str) -> None:
        """Queue a stream's current advice (read when it opened) unless a tick as new is
        queued for it already: it goes out in order with the pushed ones."""
        reason = subscription.admit(maneuver_id, k, "advice")
        if reason is not None:
            self._dropped(maneuver_id, k, reason, "a stream's current advice")
            return
        subscription.offer(Frame(text, maneuver_id, k, "advice", False))

    def _dropped(self, maneuver_id: str, k: int, reason: str, what: str) -> None:
        self.metrics.pushes_dropped.labels(reason).inc()
        if reason == "older":
            log.warning(
                "push of %s k=%d dropped (%s): a newer tick was pushed already",
                maneuver_id,
                k,
                what,
            )

    def has_subscribers(self, vehicle_ids: Iterable[str]) -> bool:
        """Whether any of the vehicles has a stream open here."""
        return any(v in self._subscribers for v in vehicle_ids)

    @property
    def watched(self) -> bool:
        """Whether anyone watches every tick here (the live stream)."""
        return self.watcher is not None and self.watcher.watched

    def wake(self, maneuver_id: str) -> None:
        """Wake the long polls of the maneuver (it ticked on another replica)."""
        event = self._ticked.pop(maneuver_id, None)
        if event is not None:
            event.set()

    # -- from the ticks' threads (or, relayed from another replica, the event loop) -----

    def ticked(self, maneuver: ManeuverRecord, record: TickRecord, started: float | None) -> None:
        """Push tick ``record`` of ``maneuver``: its advice to every participant, the
        whole record to its CAV (``started`` None: it ticked on another replica)."""
        frames: dict[str, list[tuple[str, str]]] = {}
        for vid in maneuver.participants:
            advice = pushed_advice(advice_of(maneuver, vid, record))
            frames[vid] = [("advice", advice.model_dump_json())]
        tick = PushedTick.of(maneuver.maneuver_id, record)
        frames.setdefault(maneuver.cav_id, []).insert(0, ("tick", tick.model_dump_json()))
        self._post(maneuver.maneuver_id, record.k, frames, record.phase.ended, started)
        if self.watcher is not None and self.watcher.watched:
            took = None if started is None else _wall_times(started)
            self._call(self.watcher.ticked, maneuver, record, took)

    def ended(self, maneuver: ManeuverRecord, reason: str) -> None:
        """Tell every participant that the maneuver ended early, and why."""
        text = PushedEnded(
            maneuver_id=maneuver.maneuver_id, phase=Phase(maneuver.phase), reason=reason
        ).model_dump_json()
        frames = {v: [("ended", text)] for v in maneuver.participants}
        self._post(maneuver.maneuver_id, maneuver.next_k, frames, True)
        if self.watcher is not None and self.watcher.watched:
            self._call(self.watcher.ended, maneuver, reason)

    def _call(self, function: Callable[..., None], *args: Any) -> None:
        """Run ``function`` on the event loop (from a tick's thread or the loop itself)."""
        loop = self._loop
        if loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(function, *args)
        except RuntimeError:  # the loop closed meanwhile (shutting down)
            return

    def _post(
        self,
        maneuver_id: str,
        k: int,
        frames: dict[str, list[tuple[str, str]]],
        final: bool,
        started: float | None = None,
    ) -> None:
        loop = self._loop
        if loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._deliver, maneuver_id, k, frames, final, started)
        except RuntimeError:  # the loop closed meanwhile (shutting down)
            return

    def _deliver(
        self,
        maneuver_id: str,
        k: int,
        frames: dict[str, list[tuple[str, str]]],
        final: bool,
        started: float | None,
    ) -> None:
        newest = self._newest.get(maneuver_id, -1)
        if k < newest:  # a tick stored or notified late: never pushed after a newer one
            self._dropped(maneuver_id, k, "older", f"k={newest} pushed here")
            return
        _remember(self._newest, maneuver_id, k, REMEMBERED_MANEUVERS)
        targets = []
        for vid, texts in frames.items():
            for s in self._subscribers.get(vid, ()):
                for kind, text in texts:
                    reason = s.admit(maneuver_id, k, kind)
                    if reason is None:
                        targets.append((s, kind, text))
                    else:
                        self._dropped(maneuver_id, k, reason, f"to {vid}")
        delivery = None
        if started is not None and targets:
            delivery = Delivery(started, len(targets), self.metrics.push_delivery.observe)
        for subscription, kind, text in targets:
            subscription.offer(Frame(text, maneuver_id, k, kind, final, delivery))
        self.metrics.pushes.inc(len(targets))
        self.wake(maneuver_id)
