"""Prometheus metrics: request latency, ticks, OCP solve times, ledger operations, reports."""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Set

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest


def _steps(first_exponent: int, last: float) -> tuple[float, ...]:
    """Bucket bounds 1, 2.5, 5 x 10^k from 10^first_exponent up to ``last``."""
    bounds = [round(m * 10.0**e, 12) for e in range(first_exponent, 3) for m in (1.0, 2.5, 5.0)]
    return tuple(b for b in bounds if b <= last)


LATENCY_BUCKETS_S = _steps(-4, 5.0)
"""HTTP requests: from 100 µs to 5 s."""
SOLVE_BUCKETS_S = _steps(-6, 1.0)
"""OCP solves: the fast solvers take microseconds (3-8 µs), IPOPT milliseconds."""


class Metrics:
    """One registry per application, so that several apps in one process do not clash."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Histogram(
            "sp_request_seconds",
            "HTTP request latency",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.ticks = Counter("sp_ticks_total", "SP ticks run", ["phase"], registry=self.registry)
        self.solves = Histogram(
            "sp_ocp_solve_seconds",
            "OCP solve time per kind",
            ["kind"],
            buckets=SOLVE_BUCKETS_S,
            registry=self.registry,
        )
        self.ledger_operations = Counter(
            "sp_ledger_operations_total",
            "ledger writes by the service",
            ["operation"],
            registry=self.registry,
        )
        self._report_metrics()
        self.tick_lateness = Histogram(
            "sp_tick_lateness_seconds",
            "how late a wall tick started after t_k plus the report grace",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.tick_duration = Histogram(
            "sp_tick_seconds",
            "a tick from its start to stored, assessed and pushed",
            ["clock"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.tick_overruns = Counter(
            "sp_tick_overruns_total",
            "wall ticks that finished after their sampling period ended (never skipped)",
            registry=self.registry,
        )
        self.lost_vehicles = Counter(
            "sp_lost_vehicles_total",
            "participants silent past the bound at a wall tick (their maneuver ends)",
            registry=self.registry,
        )
        self.pushes = Counter(
            "sp_pushes_total", "frames pushed to open streams", registry=self.registry
        )
        self.push_delivery = Histogram(
            "sp_push_delivery_seconds",
            "from a tick's start to the last participant's stream sending its frame",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )

        self._replica_metrics()

    def _report_metrics(self) -> None:
        """The state reports' path: what became of them, their batches, the streams, and
        the collector's pauses (which stop every report under way)."""
        self.reports = Counter(
            "sp_reports_total", "state reports received", ["outcome"], registry=self.registry
        )
        self.report_batches = Histogram(
            "sp_report_batch_seconds",
            "time to store one batch of state reports",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.report_batches_handed_over = Counter(
            "sp_report_batches_handed_over_total",
            "report batches written by a worker thread because SQLite's write lock was held",
            registry=self.registry,
        )
        self.gc_pauses = Histogram(
            "sp_gc_pause_seconds",
            "the collector's pauses of the whole process, by generation",
            ["generation"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.websocket_messages = Counter(
            "sp_websocket_messages_total",
            "WebSocket messages",
            ["outcome"],
            registry=self.registry,
        )
        self._collector: Callable[[str, dict[str, int]], None] | None = None

    def _replica_metrics(self) -> None:
        """What a replica among several shows: its leases, and the pushes between them."""
        self.leases_held = Gauge(
            "sp_leases_held",
            "wall maneuvers this replica holds the lease of (ticks)",
            registry=self.registry,
        )
        self.lease = Gauge(
            "sp_lease",
            "1 for each wall maneuver this replica ticks",
            ["maneuver_id"],
            registry=self.registry,
        )
        self.replicas_seen = Gauge(
            "sp_replicas_seen",
            "replicas alive on the database, as this one last saw",
            registry=self.registry,
        )
        self.relayed = Counter(
            "sp_relay_notifications_total",
            "tick notifications between replicas",
            ["direction"],
            registry=self.registry,
        )
        self.relay_delay = Histogram(
            "sp_relay_delay_seconds",
            "from a tick stored on another replica to its frames queued on this one's streams",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self._shown: set[str] = set()
        self._clock_metrics()

    def _clock_metrics(self) -> None:
        """The agreed clock (``app.agreed_clock``) and what it keeps from happening."""
        self.clock_offset = Gauge(
            "sp_clock_offset_seconds",
            "the database's clock minus this replica's, as last read",
            registry=self.registry,
        )
        self.clock_skewed = Gauge(
            "sp_clock_skewed",
            "1 while this replica's clock is off the database's past the bound (no lease)",
            registry=self.registry,
        )
        self.ticks_held_back = Counter(
            "sp_ticks_held_back_total",
            "wall ticks woken before their t_k by the database's clock that waited for it",
            registry=self.registry,
        )
        self.pushes_dropped = Counter(
            "sp_pushes_dropped_total",
            "ticks not pushed to a stream: older than (older) or the same as (repeated) one "
            "it was given",
            ["reason"],
            registry=self.registry,
        )

    def show_clock(self, offset_s: float, skewed: bool) -> None:
        self.clock_offset.set(offset_s)
        self.clock_skewed.set(1 if skewed else 0)

    def show_leases(self, held: Set[str], replicas: int) -> None:
        """The leases held now (one series per maneuver, removed when given back)."""
        for gone in self._shown - held:
            self.lease.remove(gone)
        for maneuver_id in held - self._shown:
            self.lease.labels(maneuver_id).set(1)
        self._shown = set(held)
        self.leases_held.set(len(held))
        self.replicas_seen.set(replicas)

    def watch_collector(self) -> None:
        """Time every pass of Python's garbage collector (it stops every thread)."""
        started: list[float] = []
        children = [self.gc_pauses.labels(str(g)) for g in range(3)]

        def timed(phase: str, info: dict[str, int]) -> None:
            if phase == "start":
                started[:] = [time.perf_counter()]
            elif started:
                children[info["generation"]].observe(time.perf_counter() - started[0])

        gc.callbacks.append(timed)
        self._collector = timed

    def stop_watching(self) -> None:
        if self._collector in gc.callbacks:
            gc.callbacks.remove(self._collector)
        self._collector = None

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
