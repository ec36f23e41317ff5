"""The operator's live stream: every tick the SP makes (on any replica), the vehicles'
latest states and the service's health, to every viewer of ``/live``.

The ticks come from the push hub (``app.push.Hub``): its own ticks from the tick
threads and the other replicas' through the relay, the same path the vehicles' streams
take. The hub hands each one to ``LiveFeed.ticked`` on the event loop, which only queues
it (a bounded inbox, the oldest dropped past it): a tick never waits for a viewer. One
task per process turns a batch of queued ticks into frames, reading the participants'
states in one worker-thread call; another, once a sampling period while anyone watches,
reads every vehicle's latest state, and once a second sends the health.

Each viewer has a bounded queue. A viewer whose queue is full (it stopped reading, or
reads slower than the road moves) is dropped (``dropped`` set: its stream closes it) and
counted; the others and the ticks go on.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

from prometheus_client.metrics import MetricWrapperBase

from app.errors import Overloaded
from app.metrics import Metrics
from app.sp.documents import json_text
from app.supervisor import Loops
from planner.record import Phase, TickRecord
from registry import ManeuverRecord, Registry, StateReport
from wire.clock import road_time_s
from wire.live import (
    EndedFrame,
    HealthFrame,
    RoadFrame,
)

log = logging.getLogger("app")

VIEWER_FRAMES = 256
"""Frames a viewer may have waiting; past it the viewer is dropped."""
MAX_VIEWERS = 32
INBOX_TICKS = 4_096
"""Ticks waiting to be shown; past it the oldest is dropped (counted)."""
BATCH_TICKS = 500
MAX_ROAD_VEHICLES = 5_000
"""Vehicles one ``vehicles`` frame holds at most."""
STATE_WINDOW_S = 0.5
"""How far before t_k a participant's state at the tick is looked for."""
TIME_TOLERANCE_S = 1e-6
GONE_AFTER_S = 10.0
"""A vehicle whose latest report is this much older than the newest left the road."""
HEALTH_EVERY_S = 1.0
RATE_WINDOW_S = 10.0
"""The window of ``ticks_per_s`` and of the lateness p99."""


class Viewer:
    """One open live stream: the frames (JSON texts) it has not sent yet, at most
    ``VIEWER_FRAMES``, and whether it was dropped. Offered from any thread or event loop
    (the feed's); read on the loop of the stream that opened it."""

    def __init__(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._frames: deque[str] = deque()
        self._ready = asyncio.Event()
        self.dropped = asyncio.Event()
        self._dropped = False

    def __len__(self) -> int:
        return len(self._frames)

    def offer(self, text: str) -> bool:
        """Queue a frame; False (and dropped) when ``VIEWER_FRAMES`` wait already."""
        if self._dropped:
            return False
        if len(self._frames) >= VIEWER_FRAMES:
            self._dropped = True
            self._on_own_loop(self.dropped.set)
            return False
        self._frames.append(text)
        self._on_own_loop(self._ready.set)
        return True

    async def next(self) -> str:
        """The oldest frame not sent yet (waiting for one)."""
        while True:
            if self._frames:
                return self._frames.popleft()
            self._ready.clear()
            if not self._frames:  # one offered since is followed by its _ready.set()
                await self._ready.wait()

    def _on_own_loop(self, signal: Callable[[], None]) -> None:
        try:
            here = asyncio.get_running_loop()
        except RuntimeError:
            here = None
        if here is self.loop:
            signal()
        elif not self.loop.is_closed():
            self.loop.call_soon_threadsafe(signal)


def _state(report: StateReport) -> dict[str, float]:
    """A ``wire.live.VehicleState`` document."""
    return {
        "time_s": report.generation_time_s,
        "x_m": report.x_m,
        "y_m": report.y_m,
        "heading_rad": report.heading_rad,
        "speed_mps": report.speed_mps,
    }


def _samples(metric: MetricWrapperBase) -> list[Any]:
    return [s for family in metric.collect() for s in family.samples]


def _total(metric: MetricWrapperBase) -> float:
    return sum(s.value for s in _samples(metric) if s.name.endswith("_total"))


Buckets = list[tuple[float, float]]
"""A histogram's cumulative counts by upper bound."""


def buckets_of(metric: MetricWrapperBase) -> Buckets:
    return [(float(s.labels["le"]), s.value) for s in _samples(metric) if "le" in s.labels]


def p99_ms(now: Buckets, before: Buckets | None = None) -> float | None:
    """The upper bound of the bucket that holds the 99th percentile of what was observed
    since ``before`` (a reading of the same histogram; None: since it was made), or None
    when nothing was."""
    earlier = dict(before or [])
    since = [(bound, count - earlier.get(bound, 0.0)) for bound, count in now]
    total = since[-1][1] if since else 0
    if total <= 0:
        return None
    for bound, cumulative in since:
        if cumulative >= 0.99 * total:
            return None if bound == float("inf") else 1000 * bound
    return None


class LiveFeed:
    def __init__(
        self,
        registry: Registry,
        metrics: Metrics,
        road: RoadFrame,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        offload: Callable[..., Awaitable[Any]] = asyncio.to_thread,
        grace_s: float = 0.0,
    ) -> None:
        """``offload`` runs a registry read off the event loop (a worker thread);
        ``grace_s`` is the report grace a wall tick starts after its t_k."""
        self.registry, self.metrics, self.road = registry, metrics, road
        self.grace_s = grace_s
        self.period_s, self.clock, self.sleep, self.offload = period_s, clock, sleep, offload
        self.viewers: set[Viewer] = set()
        self.dropped_viewers = 0
        self.dropped_ticks = 0
        self._inbox: deque[EndedFrame | tuple[ManeuverRecord, TickRecord, Any]] = deque(
            maxlen=INBOX_TICKS
        )
        self._ready = asyncio.Event()
        self._shown: deque[float] = deque(maxlen=100_000)
        """When each tick was shown (``clock``), for ``ticks_per_s``."""
        self._kinds: dict[str, tuple[str, float]] = {}
        self._lateness: deque[tuple[float, Buckets]] = deque()
        """Readings of the lateness histogram over the last ``RATE_WINDOW_S``."""
        self.loops = Loops("live feed")

    @property
    def watched(self) -> bool:
        return bool(self.viewers)

    def start(self) -> None:
        """Its two loops (a part of the service's supervisor, ``app.supervisor``)."""
        self.loops.spawn(self._showing())
        self.loops.spawn(self._pacing())

    async def stop(self) -> None:
        await self.loops.cancel()

    def join(self) -> Viewer:
        if len(self.viewers) >= MAX_VIEWERS:
            raise Overloaded(f"{MAX_VIEWERS} live viewers already: try again later", 5.0)
        viewer = Viewer()
        self.viewers.add(viewer)
        viewer.offer(self.road.model_dump_json())
        return viewer

    def leave(self, viewer: Viewer) -> None:
        self.viewers.discard(viewer)

    # -- from the hub, on the event loop --------------------------------------------------

    def ticked(
        self, maneuver: ManeuverRecord, record: TickRecord, took: tuple[float, float] | None
    ) -> None:
        self._queue((maneuver, record, self.tick_health(maneuver, record, took)))

    def tick_health(
        self, maneuver: ManeuverRecord, record: TickRecord, took: tuple[float, float] | None
    ) -> dict[str, Any] | None:
        """A wall tick's lateness (from t_k plus the grace to its start), duration and
        whether it overran its period, when this process made it (``wire.live.TickHealth``)."""
        if took is None or maneuver.clock != "wall":
            return None  # relayed, or a stepped tick (the client's clock, not the road's)
        due_s = record.time_s + self.grace_s
        started_s, ended_s = road_time_s(took[0]), road_time_s(took[1])
        return {
            "lateness_ms": round(1000 * max(0.0, started_s - due_s), 3),
            "duration_ms": round(1000 * (took[1] - took[0]), 3),
            "overran": ended_s > due_s + self.period_s,
        }

    def ended(self, maneuver: ManeuverRecord, reason: str) -> None:
        frame = EndedFrame(
            maneuver_id=maneuver.maneuver_id, phase=Phase(maneuver.phase), reason=reason
        )
        self._queue(frame)

    def _queue(self, item: Any) -> None:
        if not self.viewers:
            return
        if len(self._inbox) == self._inbox.maxlen:
            self.dropped_ticks += 1
        self._inbox.append(item)
        self._ready.set()

    # -- the feed's own tasks -------------------------------------------------------------

    def send(self, text: str) -> None:
        """Offer a frame to every viewer; drop those that cannot take it."""
        for viewer in list(self.viewers):
            if not viewer.offer(text):
                self.viewers.discard(viewer)
                self.dropped_viewers += 1
                log.warning("a live viewer was dropped: %d frames unread", VIEWER_FRAMES)

    async def _showing(self) -> None:
        while True:
            await self._ready.wait()
            self._ready.clear()
            batch = [self._inbox.popleft() for _ in range(min(len(self._inbox), BATCH_TICKS))]
            if self._inbox:
                self._ready.set()
            try:
                await self.show(batch)
            except Exception:  # noqa: BLE001 - one bad batch must not stop the feed
                log.exception("live feed: showing %d ticks failed", len(batch))

    async def show(self, batch: list[Any]) -> None:
        """Send a batch of ticks (and ends) with their participants' states at each tick
        (read and encoded off the event loop)."""
        for is_tick, text in await self.offload(self.frames_of, batch):
            if is_tick:
                self._shown.append(self.clock())
            self.send(text)

    def frames_of(self, batch: list[Any]) -> list[tuple[bool, str]]:
        """Each item's frame as JSON text (a ``TickFrame`` or an ``EndedFrame``), encoded
        by pydantic-core from the records as they are (a worker thread)."""
        ticks = [item[:2] for item in batch if isinstance(item, tuple)]
        states = iter(self.states_at(ticks) if ticks else [])
        texts = []
        for item in batch:
            if isinstance(item, EndedFrame):
                texts.append((False, item.model_dump_json()))
                continue
            maneuver, record, health = item
            frame = {
                "type": "tick",
                "maneuver_id": maneuver.maneuver_id,
                "cav_id": maneuver.cav_id,
                "obstacle_id": maneuver.obstacle_id,
                "participants": list(maneuver.participants),
                "record": record,
                "states": next(states),
                "health": health,
            }
            texts.append((True, json_text(frame)))
        return texts

    def states_at(
        self, ticks: list[tuple[ManeuverRecord, TickRecord]]
    ) -> list[dict[str, dict[str, float]]]:
        """Each tick's participants' newest reports generated by its t_k, as
        ``wire.live.VehicleState`` documents: their latest, or, for those that reported
        again since, from their recent history (a second read)."""
        wanted = sorted({v for maneuver, _ in ticks for v in maneuver.participants})
        latest = self.registry.reports.latest(wanted)
        oldest = min(record.time_s for _, record in ticks) + TIME_TOLERANCE_S
        newer = [v for v in wanted if v in latest and latest[v].generation_time_s > oldest]
        history = {}
        if newer:  # reported again since a tick: its state at the tick is in the history
            newest = max(record.time_s for _, record in ticks) + TIME_TOLERANCE_S
            history = self.registry.reports.between(newer, oldest - STATE_WINDOW_S, newest)
        found = []
        for maneuver, record in ticks:
            at = record.time_s + TIME_TOLERANCE_S
            states = {}
            for v in maneuver.participants:
                report = latest.get(v)
                if report is not None and report.generation_time_s > at:
                    before = [r for r in history.get(v, []) if r.generation_time_s <= at]
                    report = before[-1] if before else None  # none kept: not shown
                if report is not None:
                    states[v] = _state(report)
            found.append(states)
        return found

    async def _pacing(self) -> None:
        last_health = -HEALTH_EVERY_S
        while True:
            await self.sleep(self.period_s)
            if not self.viewers:
                continue
            try:
                self.send(await self.offload(self.vehicles))
            except Exception:  # noqa: BLE001 - the next period reads again
                log.exception("live feed: reading the vehicles failed")
            if self.clock() - last_health >= HEALTH_EVERY_S:
                last_health = self.clock()
                self.send(self.health().model_dump_json())

    def vehicles(self) -> str:
        """Every vehicle's latest state, a ``VehiclesFrame`` as JSON text, but those
        silent for ``GONE_AFTER_S`` before the newest report (they left the road) (a
        worker thread: it reads the registry)."""
        latest = self.registry.reports.latest()
        unknown = [v for v in latest if v not in self._kinds]
        if unknown:
            for v, record in self.registry.vehicles.many(unknown).items():
                self._kinds[v] = (record.station_type, record.proclivity)
        newest = max((r.generation_time_s for r in latest.values()), default=0.0)
        on_road = [r for r in latest.values() if r.generation_time_s >= newest - GONE_AFTER_S]
        shown = sorted(on_road, key=lambda r: r.vehicle_id)[:MAX_ROAD_VEHICLES]
        vehicles = []
        for r in shown:
            kind, proclivity = self._kinds.get(r.vehicle_id, ("HDV", 1.0))
            if kind != "RSU":
                vehicles.append(
                    {"station_id": r.vehicle_id, "station_type": kind, "proclivity": proclivity}
                    | _state(r)
                )
        return json_text({"type": "vehicles", "time_s": newest, "vehicles": vehicles})

    def health(self) -> HealthFrame:
        now = self.clock()
        while self._shown and self._shown[0] < now - RATE_WINDOW_S:
            self._shown.popleft()
        m = self.metrics
        replicas = int(sum(s.value for s in _samples(m.replicas_seen)))
        lateness = buckets_of(m.tick_lateness)
        self._lateness.append((now, lateness))
        while self._lateness[0][0] < now - RATE_WINDOW_S:
            self._lateness.popleft()
        return HealthFrame(
            time_s=time.time(),
            ticks_per_s=len(self._shown) / RATE_WINDOW_S,
            lateness_p99_ms=p99_ms(lateness, self._lateness[0][1]),
            overruns=int(_total(m.tick_overruns)),
            lost_vehicles=int(_total(m.lost_vehicles)),
            replicas=max(1, replicas),
            viewers=len(self.viewers),
            viewers_dropped=self.dropped_viewers,
        )
