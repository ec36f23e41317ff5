"""Ledger benchmark: settled tolls/s, assessments/s and single transfers/s at 1 and 8 clients.

    python bench/ledger.py [--quick] [--database-url URL] [--pgledger DIR] --json FILE

Without ``--database-url`` it runs on a fresh SQLite file in a temporary
folder. On PostgreSQL it works in a fresh schema that it drops at the end.
One client runs the toll life cycle: per period, ``open_period`` (each human
driver commits a pending toll), one ``record_assessments`` batch per tick for
every participant, then ``close_period`` (post the charges, void the rest).
It also times single ``top_up`` transfers, then runs ``verify()`` and counts
the tokens created or lost (must be 0).

- ``settled_tolls_per_s``: tolls / time spent in open_period + close_period.
- ``assessments_per_s``: assessment rows / time spent in record_assessments.
- ``assessments_per_s_by_writers``: ``{"1": ..., "2": ..., "4": ...}``, assessment rows
  per second of wall time with that many writers at once, each ticking periods of its
  own (threads sharing one ``Ledger``, as the service's concurrent ticks do); the median
  over the rounds.
- ``transfers_per_s``: single top-ups per second, one transfer per call.
- ``p50_ms`` / ``p99_ms``: over every timed call; ``latency_ms`` per operation.
- ``single_transfers_per_s`` / ``single_p99_ms``: ``{"1": ..., "8": ...}``, single
  transfers between random wallets, each its own operation (as pgledger's own
  performance check does), by 1 and by 8 clients at once for a fixed time; the median
  over ``--rounds`` rounds. The clients run as threads of one process, each on its own
  connection (as pgledger's check runs its workers; ours share one ``Ledger``, as the
  service's handlers do, and it combines their concurrent transfers into one call),
  and, unless ``--quick``, as processes too, one client each: ``single_by_shape``
  holds both; the top-level keys are the first shape of ``--shapes``.
- ``single_combined_per_call``: our transfers per database call in the threads' rounds.
- ``single_idle_share``: ``{"1": ..., "8": ...}``, the share of the machine's CPU time
  left idle during the rounds (from ``/proc/stat``; null where there is none): a ledger
  whose rate is held by one call in flight leaves cores idle, one held by the CPU not.

With ``--pgledger DIR`` (a checkout of pgledger: its ``pgledger.sql`` and
``vendor/scoville-pgsql-ulid/*.sql``; PostgreSQL only) the same single-transfer load
also runs against pgledger, applied to a schema of its own, in the same rounds,
interleaved with ours (ours 1, pgledger 1, ours 8, pgledger 8, ...), and
``pgledger`` holds its figures and the ratios ours / pgledger.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import multiprocessing
import random
import statistics
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

# Run as `python bench/ledger.py`, this file's folder comes first on sys.path and its
# name would shadow the `ledger` package: take the folder off before importing it.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from sqlalchemy import create_engine, text  # noqa: E402

from db.engine import make_engine  # noqa: E402
from ledger.errors import LedgerError  # noqa: E402
from ledger.pg_path import PostgresPath  # noqa: E402
from ledger.schemas import AssessmentRow  # noqa: E402
from ledger.service import ISSUANCE, Ledger, create_ledger  # noqa: E402


@dataclass(frozen=True)
class Workload:
    periods: int
    humans_per_period: int
    cavs_per_period: int
    ticks_per_period: int
    wallets: int
    top_ups: int


QUICK = Workload(
    periods=30,
    humans_per_period=100,
    cavs_per_period=10,
    ticks_per_period=20,
    wallets=400,
    top_ups=300,
)
FULL = Workload(
    periods=150,
    humans_per_period=100,
    cavs_per_period=10,
    ticks_per_period=40,
    wallets=1000,
    top_ups=2000,
)


@dataclass(frozen=True)
class SingleLoad:
    clients: tuple[int, ...]
    seconds: float
    """How long each client runs, per round."""
    rounds: int
    wallets: int
    """Random pairs among these (as pgledger's check picks among its accounts)."""
    shapes: tuple[str, ...] = ("threads", "processes")
    """How the clients run: ``threads`` of one process (the first is the headline)
    and/or ``processes``, one client each."""


QUICK_SINGLE = SingleLoad(clients=(1, 8), seconds=1.0, rounds=1, wallets=100, shapes=("threads",))
FULL_SINGLE = SingleLoad(clients=(1, 8), seconds=5.0, rounds=3, wallets=100)


@dataclass(frozen=True)
class TickLoad:
    clients: tuple[int, ...]
    """Writers at once, each ticking periods of its own."""
    periods: int
    """Periods per writer and round."""
    rounds: int


QUICK_TICKS = TickLoad(clients=(1, 2, 4), periods=1, rounds=1)
FULL_TICKS = TickLoad(clients=(1, 2, 4), periods=2, rounds=3)
MAX_OPS_PER_CLIENT = 1_000_000
"""A bound on every client's loop besides its time."""


@dataclass
class Timings:
    samples_s: dict[str, list[float]] = field(default_factory=dict)

    def time(self, name: str, call: Callable[..., Any], *args: Any) -> Any:
        start = time.perf_counter()
        result = call(*args)
        self.samples_s.setdefault(name, []).append(time.perf_counter() - start)
        return result

    def total_s(self, *names: str) -> float:
        return sum(sum(self.samples_s.get(name, [])) for name in names)


def percentile_ms(samples_s: list[float], q: float) -> float:
    ordered = sorted(samples_s)
    index = min(len(ordered) - 1, max(0, round(q / 100 * len(ordered)) - 1))
    return ordered[index] * 1000


@contextmanager
def database(url: str | None) -> Iterator[tuple[str, str]]:
    """(url, backend) of a fresh database; PostgreSQL gets a schema that is dropped."""
    if url is None:
        with tempfile.TemporaryDirectory() as folder:
            yield f"sqlite:///{Path(folder) / 'bench.sqlite3'}", "sqlite"
        return
    if not url.startswith("postgresql"):
        yield url, "sqlite"
        return
    schema = f"ledger_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(url)
    try:
        with admin.begin() as conn:
            conn.execute(text(f'CREATE SCHEMA "{schema}"'))
        separator = "&" if "?" in url else "?"
        yield f"{url}{separator}options={quote(f'-csearch_path={schema}')}", "postgresql"
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()


def run_periods(ledger: Ledger, work: Workload, timings: Timings, rng: random.Random) -> int:
    humans, cavs = _wallets(ledger, "", work.wallets, work.cavs_per_period, 1_000_000)
    tolls_settled = 0
    for p in range(work.periods):
        period_id = f"bench-p{p}"
        members = rng.sample(humans, work.humans_per_period)
        tolls = {vehicle_id: rng.randint(50, 200) for vehicle_id in members}
        tolls.update(dict.fromkeys(cavs, 0))
        timings.time("open_period", ledger.open_period, period_id, tolls)
        global_cost = 0.0
        for k in range(1, work.ticks_per_period + 1):
            rows = [_row(vehicle_id, rng) for vehicle_id in members]
            rows += [AssessmentRow(v, 0.0, 1.0, 1.0, 1.0, 0.0) for v in cavs]
            global_cost += 0.01
            timings.time(
                "record_assessments", ledger.record_assessments, period_id, k, global_cost, rows
            )
        timings.time("close_period", ledger.close_period, period_id)
        tolls_settled += len(members)
    return tolls_settled


def concurrent_ticks(ledger: Ledger, work: Workload, load: TickLoad) -> dict[str, Any]:
    """Assessment rows/s by writers at once, each ticking periods of its own (as the
    service's concurrent ticks of different maneuvers do, threads sharing one ``Ledger``):
    rows over the wall time; the median over the rounds. The periods are closed after."""
    rates: dict[str, list[float]] = {}
    for r in range(load.rounds):
        for clients in load.clients:
            rate = _tick_round(ledger, work, load, clients, f"t{r}c{clients}")
            rates.setdefault(str(clients), []).append(rate)
    return {c: statistics.median(runs) for c, runs in rates.items()}


def _tick_round(ledger: Ledger, work: Workload, load: TickLoad, clients: int, tag: str) -> float:
    """Rows/s of ``clients`` tick writers started together; their periods closed after."""
    plans = [_tick_plan(ledger, work, load, f"{tag}w{i}") for i in range(clients)]
    start = threading.Barrier(clients + 1)
    errors: list[BaseException] = []

    def writer(plan: tuple[list[str], list[str], list[str]], seed: int) -> None:
        humans, cavs, periods = plan
        rng = random.Random(seed)
        start.wait()
        try:
            for period_id in periods:
                for k in range(1, work.ticks_per_period + 1):
                    rows = [_row(v, rng) for v in humans]
                    rows += [AssessmentRow(v, 0.0, 1.0, 1.0, 1.0, 0.0) for v in cavs]
                    ledger.record_assessments(period_id, k, 0.01 * k, rows)
        except BaseException as exc:  # noqa: BLE001 - raised below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(plan, i)) for i, plan in enumerate(plans)]
    for thread in threads:
        thread.start()
    start.wait()
    began = time.perf_counter()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - began
    if errors:
        raise RuntimeError(f"a tick writer failed: {errors[0]!r}")
    for _, _, periods in plans:
        for period_id in periods:
            ledger.close_period(period_id)
    rows_per_writer = (
        load.periods * work.ticks_per_period * (work.humans_per_period + work.cavs_per_period)
    )
    return clients * rows_per_writer / elapsed


def _tick_plan(
    ledger: Ledger, work: Workload, load: TickLoad, tag: str
) -> tuple[list[str], list[str], list[str]]:
    """One writer's drivers (funded), CAVs and open periods."""
    humans, cavs = _wallets(ledger, tag, work.humans_per_period, work.cavs_per_period, 1_000)
    periods = [f"{tag}p{p}" for p in range(load.periods)]
    for period_id in periods:
        ledger.open_period(period_id, {**dict.fromkeys(humans, 100), **dict.fromkeys(cavs, 0)})
    return humans, cavs, periods


def _wallets(
    ledger: Ledger, tag: str, humans: int, cavs: int, tokens: int
) -> tuple[list[str], list[str]]:
    """``humans`` funded drivers' wallets and ``cavs`` CAVs' (ids ``{tag}h0``, ``{tag}c0``...)."""
    drivers = [f"{tag}h{i}" for i in range(humans)]
    automated = [f"{tag}c{i}" for i in range(cavs)]
    for vehicle_id in drivers:
        ledger.create_wallet(vehicle_id)
        ledger.top_up(vehicle_id, tokens, transfer_id=f"seed-{vehicle_id}")
    for vehicle_id in automated:
        ledger.create_wallet(vehicle_id, is_human=False)
    return drivers, automated


def _row(vehicle_id: str, rng: random.Random) -> AssessmentRow:
    compliance = 1.0 if rng.random() < 0.6 else rng.random()
    return AssessmentRow(
        vehicle_id, rng.uniform(0, 0.2), compliance, compliance, 0.5, (1 - compliance) * 3
    )


def run(
    url: str,
    backend: str,
    work: Workload,
    single: SingleLoad,
    pgledger: Path | None,
    ticks: TickLoad = QUICK_TICKS,
) -> dict[str, Any]:
    ledger = create_ledger(url)
    timings = Timings()
    rng = random.Random(42)
    try:
        tolls_settled = run_periods(ledger, work, timings, rng)
        by_writers = concurrent_ticks(ledger, work, ticks)
        for i in range(work.top_ups):
            timings.time("top_up", ledger.top_up, "h0", 1, f"bench-t{i}")
        timings.time("seal", ledger.seal)
        fund_single_wallets(ledger, single)
        ledger.engine.dispose()  # the client processes open their own connections
        singles = run_single(url, single, pgledger if backend == "postgresql" else None)
        timings.time("seal", ledger.seal)
        verify_start = time.perf_counter()
        report = ledger.verify()
        verify_s = time.perf_counter() - verify_start
        issuance = ledger.get_account(ISSUANCE)
        totals = ledger.totals()
    finally:
        ledger.engine.dispose()
    issued = issuance.debits_posted_tokens - issuance.credits_posted_tokens
    held = totals["credits_posted_tokens"] - totals["debits_posted_tokens"] + issued
    unbalanced = abs(totals["debits_pending_tokens"] - totals["credits_pending_tokens"])
    rows = work.periods * work.ticks_per_period * (work.humans_per_period + work.cavs_per_period)
    every = [s for name, samples in timings.samples_s.items() if name != "seal" for s in samples]
    result = {
        "backend": backend,
        "workload": work.__dict__,
        "single_load": single.__dict__,
        "settled_tolls_per_s": tolls_settled / timings.total_s("open_period", "close_period"),
        "assessments_per_s": rows / timings.total_s("record_assessments"),
        "assessments_per_s_by_writers": by_writers,
        "transfers_per_s": work.top_ups / timings.total_s("top_up"),
        "single_transfers_per_s": singles["ours"]["single_transfers_per_s"],
        "single_p99_ms": singles["ours"]["single_p99_ms"],
        "single_idle_share": singles["ours"]["single_idle_share"],
        "single_rounds": singles["ours"]["rounds"],
        "single_shape": single.shapes[0],
        "single_by_shape": singles["ours"]["by_shape"],
        "single_combined_per_call": (
            sum(n for n, _ in COMBINED) / sum(c for _, c in COMBINED)
            if any(c for _, c in COMBINED)
            else None
        ),
        "p50_ms": percentile_ms(every, 50),
        "p99_ms": percentile_ms(every, 99),
        "latency_ms": {
            name: {"p50": percentile_ms(s, 50), "p99": percentile_ms(s, 99), "calls": len(s)}
            for name, s in timings.samples_s.items()
        },
        "verify_clean": report.clean,
        "verify_s": verify_s,
        "journal_rows": report.journal_rows,
        "unsealed_rows": report.unsealed_rows,
        "tokens_created_or_lost": abs(held - issued) + unbalanced,
    }
    if "pgledger" in singles:
        theirs = singles["pgledger"]
        theirs["ratio_single_transfers"] = ratios(
            result["single_transfers_per_s"], theirs["single_transfers_per_s"]
        )
        for shape, figures in theirs["by_shape"].items():
            figures["ratio_single_transfers"] = ratios(
                result["single_by_shape"][shape]["single_transfers_per_s"],
                figures["single_transfers_per_s"],
            )
        result["pgledger"] = theirs
    return result


SEAL_EVERY_S = 1.0
"""How often the benchmark's sealer runs (what a scheduler would do)."""


def _client(
    target: str, url: str, index: int, run_id: str, load: SingleLoad, start: Any, queue: Any
) -> None:
    """One client process: single transfers between random wallets for ``load.seconds``."""
    transfer = _ours(url) if target == "ours" else _pgledger(url)
    latencies: list[float] = []
    try:
        _transfers(transfer, index, run_id, load, start, latencies)
        queue.put((index, latencies, None))
    except Exception as exc:  # reported by the parent
        queue.put((index, latencies, f"{type(exc).__name__}: {exc}"))


def _transfers(
    transfer: Callable[[str, int, int, int], Any],
    index: int,
    run_id: str,
    load: SingleLoad,
    start: Any,
    latencies: list[float],
) -> None:
    """One client's loop: a warm-up transfer, the start together, then timed transfers."""
    rng = random.Random(f"{run_id}-{index}")
    transfer(f"{run_id}-{index}-warm", 0, 1, 1)
    start.wait()
    end = time.perf_counter() + load.seconds
    for i in range(MAX_OPS_PER_CLIENT):
        if time.perf_counter() >= end:
            break
        a, b = rng.sample(range(load.wallets), 2)
        began = time.perf_counter()
        transfer(f"{run_id}-{index}-{i}", a, b, rng.randint(1, 100))
        latencies.append(time.perf_counter() - began)


def _ours(url: str, ledger: Ledger | None = None) -> Callable[[str, int, int, int], Any]:
    ledger = ledger or Ledger(make_engine(url, pool_size=1))

    def transfer(transfer_id: str, a: int, b: int, amount: int) -> Any:
        return ledger.transfer(transfer_id, f"wallet:w{a}", f"wallet:w{b}", amount)

    return transfer


def _pgledger(url: str) -> Callable[[str, int, int, int], Any]:
    import psycopg

    dsn, schema = url.split("#", 1)
    conn = psycopg.connect(dsn, autocommit=True)
    ids = [
        row[0]
        for row in conn.execute(f'SELECT id FROM "{schema}".pgledger_accounts ORDER BY name, id')
    ]
    conn.execute(f'SET search_path = "{schema}"')

    def transfer(transfer_id: str, a: int, b: int, amount: int) -> Any:
        sql = "SELECT id FROM pgledger_create_transfer(%s, %s, %s)"
        return conn.execute(sql, (ids[a], ids[b], amount)).fetchone()

    return transfer


def _sealer(url: str, stop: Any) -> None:
    ledger = Ledger(make_engine(url, pool_size=1))
    while not stop.wait(SEAL_EVERY_S):
        ledger.seal()


def machine_times() -> tuple[int, int] | None:
    """(idle, total) CPU time of the machine so far, in clock ticks (Linux), else None."""
    try:
        with open("/proc/stat", encoding="ascii") as stat:
            fields = [int(x) for x in stat.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return fields[3] + fields[4], sum(fields[:8])  # idle + iowait; without guest time


def single_round(
    target: str, url: str, clients: int, load: SingleLoad, run_id: str, shape: str
) -> tuple[float, float, float | None]:
    """(transfers/s, p99 ms, the machine's idle share) of ``clients`` clients at once,
    for ``load.seconds``."""
    before = machine_times()
    rate, p99 = _single_round(target, url, clients, load, run_id, shape)
    after = machine_times()
    if before is None or after is None or after[1] <= before[1]:
        return rate, p99, None
    return rate, p99, (after[0] - before[0]) / (after[1] - before[1])


def _single_round(
    target: str, url: str, clients: int, load: SingleLoad, run_id: str, shape: str
) -> tuple[float, float]:
    if shape == "threads":
        return thread_round(target, url, clients, load, run_id)
    context = multiprocessing.get_context("fork")
    start, queue, stop = context.Barrier(clients), context.Queue(), context.Event()
    workers = [
        context.Process(target=_client, args=(target, url, i, run_id, load, start, queue))
        for i in range(clients)
    ]
    if target == "ours":
        workers.append(context.Process(target=_sealer, args=(url, stop)))
    for worker in workers:
        worker.start()
    results = [queue.get(timeout=load.seconds + 120) for _ in range(clients)]
    stop.set()
    for worker in workers:
        worker.join(timeout=30)
    errors = [error for _, _, error in results if error]
    if errors:
        raise RuntimeError(f"{target} client failed: {errors[0]}")
    latencies = [s for _, samples, _ in results for s in samples]
    return len(latencies) / load.seconds, percentile_ms(latencies, 99)


def thread_round(
    target: str, url: str, clients: int, load: SingleLoad, run_id: str
) -> tuple[float, float]:
    """As ``single_round`` with the clients as threads of this process, each on its own
    connection, as pgledger's own check runs its workers. Ours share one ``Ledger``
    (as the service's request handlers do), which combines the single transfers its
    callers make at the same moment into one call (``ledger.combine``); the sealer
    runs in a process of its own, as in the processes' shape."""

    shared = Ledger(make_engine(url, pool_size=clients)) if target == "ours" else None
    context = multiprocessing.get_context("fork")
    stop = context.Event()
    sealer = context.Process(target=_sealer, args=(url, stop)) if shared else None
    if sealer is not None:
        sealer.start()
    start = threading.Barrier(clients)
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors: list[str] = []

    def client(index: int) -> None:
        transfer = _ours(url, shared) if shared else _pgledger(url)
        try:
            _transfers(transfer, index, run_id, load, start, latencies[index])
        except Exception as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
            start.abort()

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=load.seconds + 120)
    stop.set()
    if sealer is not None:
        sealer.join(timeout=30)
    if shared is not None:
        COMBINED.append(
            (shared._backend.combiner.items, shared._backend.combiner.calls)
            if isinstance(shared._backend, PostgresPath)
            else (0, 0)
        )
        shared.engine.dispose()
    if errors:
        raise RuntimeError(f"{target} client failed: {errors[0]}")
    every = [s for samples in latencies for s in samples]
    return len(every) / load.seconds, percentile_ms(every, 99)


COMBINED: list[tuple[int, int]] = []
"""(transfers, calls) of our clients' shared ledger, per threads round (PostgreSQL)."""


def fund_single_wallets(ledger: Ledger, load: SingleLoad) -> int:
    for w in range(load.wallets):
        ledger.create_wallet(f"w{w}")
        ledger.top_up(f"w{w}", 10**12, transfer_id=f"single-seed-{w}")
    return load.wallets * 10**12


@contextmanager
def pgledger_schema(url: str, folder: Path, wallets: int) -> Iterator[str]:
    """pgledger's SQL in a schema of its own, with ``wallets`` accounts; yields the
    psycopg DSN and the schema, as ``DSN#SCHEMA``."""
    import psycopg

    dsn = url.replace("postgresql+psycopg://", "postgresql://", 1)
    schema = f"pgledger_bench_{uuid.uuid4().hex[:10]}"
    files = sorted((folder / "vendor" / "scoville-pgsql-ulid").glob("*.sql"))
    files.append(folder / "pgledger.sql")
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f'CREATE SCHEMA "{schema}"')
        try:
            conn.execute(f'SET search_path = "{schema}", public')
            for path in files:
                conn.execute(path.read_text(encoding="utf-8"))  # type: ignore[call-overload]
            for w in range(wallets):
                conn.execute("SELECT id FROM pgledger_create_account(%s, 'USD')", (f"w{w:04d}",))
            yield f"{dsn}#{schema}"
        finally:
            conn.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')


def run_single(url: str, load: SingleLoad, pgledger: Path | None) -> dict[str, Any]:
    """The single-transfer rounds, interleaved with pgledger's when it is given."""
    targets = {"ours": url}
    samples: dict[str, dict[str, dict[int, list[tuple[float, float, float | None]]]]] = {}
    with contextlib.ExitStack() as stack:
        if pgledger is not None:
            targets["pgledger"] = stack.enter_context(pgledger_schema(url, pgledger, load.wallets))
        for shape in load.shapes:
            for r in range(load.rounds):
                for clients in load.clients:
                    for name, target_url in targets.items():
                        figures = single_round(
                            name, target_url, clients, load, f"{shape[0]}r{r}c{clients}", shape
                        )
                        samples.setdefault(name, {}).setdefault(shape, {}).setdefault(
                            clients, []
                        ).append(figures)
    result: dict[str, Any] = {}
    for name, by_shape in samples.items():
        shapes = {
            shape: {
                "single_transfers_per_s": {
                    str(c): statistics.median(f[0] for f in runs) for c, runs in by_clients.items()
                },
                "single_p99_ms": {
                    str(c): statistics.median(f[1] for f in runs) for c, runs in by_clients.items()
                },
                "single_idle_share": {
                    str(c): _median_or_none([f[2] for f in runs]) for c, runs in by_clients.items()
                },
                "rounds": {str(c): [list(f) for f in runs] for c, runs in by_clients.items()},
            }
            for shape, by_clients in by_shape.items()
        }
        result[name] = {**shapes[load.shapes[0]], "by_shape": shapes}
    return result


def _median_or_none(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.median(known) if known else None


def ratios(ours: dict[str, float], theirs: dict[str, float]) -> dict[str, float]:
    return {c: ours[c] / theirs[c] for c in theirs}


def print_table(result: dict[str, Any]) -> None:
    print(f"backend {result['backend']}  workload {result['workload']}")
    print(f"{'operation':<20}{'calls':>8}{'p50 ms':>10}{'p99 ms':>10}")
    for name, stats in result["latency_ms"].items():
        print(f"{name:<20}{stats['calls']:>8}{stats['p50']:>10.2f}{stats['p99']:>10.2f}")
    print(f"{'settled tolls/s':<28}{result['settled_tolls_per_s']:>12.0f}")
    print(f"{'assessments/s':<28}{result['assessments_per_s']:>12.0f}")
    for writers, rate in result["assessments_per_s_by_writers"].items():
        print(f"{f'assessments/s, {writers} writers':<28}{rate:>12.0f}  (rows / wall time)")
    print(f"{'top-ups/s (1 client)':<28}{result['transfers_per_s']:>12.0f}")
    theirs = result.get("pgledger")
    for shape, ours in result["single_by_shape"].items():
        for clients, rate in ours["single_transfers_per_s"].items():
            line = (
                f"{f'single transfers/s, {clients} {shape}':<28}{rate:>12.0f}"
                f"  p99 {ours['single_p99_ms'][clients]:.1f} ms"
                f"{_idle(ours['single_idle_share'][clients])}"
            )
            if theirs:
                them = theirs["by_shape"][shape]
                line += (
                    f"   pgledger {them['single_transfers_per_s'][clients]:.0f}"
                    f" (p99 {them['single_p99_ms'][clients]:.1f} ms"
                    f"{_idle(them['single_idle_share'][clients])}),"
                    f" ratio {them['ratio_single_transfers'][clients]:.2f}"
                )
            print(line)
    if result["single_combined_per_call"] is not None:
        print(f"{'transfers per call (threads)':<28}{result['single_combined_per_call']:>12.2f}")
    print(f"{'p50 / p99 ms (all calls)':<28}{result['p50_ms']:>6.2f} / {result['p99_ms']:.2f}")
    print(
        f"{'verify':<28}{'clean' if result['verify_clean'] else 'NOT CLEAN':>12}"
        f"  ({result['journal_rows']} rows, {result['verify_s']:.2f} s)"
    )
    print(f"{'tokens created or lost':<28}{result['tokens_created_or_lost']:>12}")


def _idle(share: float | None) -> str:
    return "" if share is None else f", {share:.0%} idle"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller run (under a minute)")
    parser.add_argument("--database-url", help="sqlite:///FILE or postgresql+psycopg://...")
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--pgledger", type=Path, help="a pgledger checkout to compare with")
    parser.add_argument("--rounds", type=int, help="single-transfer rounds (median taken)")
    parser.add_argument("--seconds", type=float, help="seconds per single-transfer run")
    parser.add_argument(
        "--shapes",
        help="threads and/or processes, comma-separated (default: both; --quick: threads)",
    )
    args = parser.parse_args(argv)
    single = QUICK_SINGLE if args.quick else FULL_SINGLE
    shapes = tuple(args.shapes.split(",")) if args.shapes else single.shapes
    if not shapes or set(shapes) - {"threads", "processes"}:
        parser.error(f"--shapes takes threads and/or processes, not {args.shapes!r}")
    single = dataclasses.replace(
        single,
        rounds=args.rounds or single.rounds,
        seconds=args.seconds or single.seconds,
        shapes=shapes,
    )
    if args.pgledger is not None and not (args.pgledger / "pgledger.sql").is_file():
        parser.error(f"{args.pgledger} holds no pgledger.sql")
    try:
        with database(args.database_url) as (url, backend):
            work, ticks = (QUICK, QUICK_TICKS) if args.quick else (FULL, FULL_TICKS)
            result = run(url, backend, work, single, args.pgledger, ticks)
    except (LedgerError, OSError, RuntimeError) as exc:
        print(f"bench/ledger.py: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    result["quick"] = args.quick
    print_table(result)
    args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    ok = result["verify_clean"] and result["tokens_created_or_lost"] == 0
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(main())
