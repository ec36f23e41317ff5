"""Ledger benchmark: settled tolls/s and assessments/s, with p50/p99 latency.

    python bench/ledger.py [--quick] [--database-url URL] --json FILE

Without ``--database-url`` it runs on a fresh SQLite file in a temporary
folder. On PostgreSQL it works in a fresh schema that it drops at the end.
One client runs the toll life cycle: per period, ``open_period`` (each human
driver commits a pending toll), one ``record_assessments`` batch per tick for
every participant, then ``close_period`` (post the charges, void the rest).
It also times single ``top_up`` transfers, then runs ``verify()`` and counts
the tokens created or lost (must be 0).

- ``settled_tolls_per_s``: tolls / time spent in open_period + close_period.
- ``assessments_per_s``: assessment rows / time spent in record_assessments.
- ``transfers_per_s``: single top-ups per second, one transfer per call.
- ``p50_ms`` / ``p99_ms``: over every timed call; ``latency_ms`` per operation.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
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

from ledger.errors import LedgerError  # noqa: E402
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


QUICK = Workload(periods=30, humans_per_period=100, cavs_per_period=10, ticks_per_period=20,
                 wallets=400, top_ups=300)  # fmt: skip
FULL = Workload(periods=150, humans_per_period=100, cavs_per_period=10, ticks_per_period=40,
                wallets=1000, top_ups=2000)  # fmt: skip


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
    humans = [f"h{i}" for i in range(work.wallets)]
    cavs = [f"c{i}" for i in range(work.cavs_per_period)]
    for vehicle_id in humans:
        ledger.create_wallet(vehicle_id)
        ledger.top_up(vehicle_id, 1_000_000, transfer_id=f"seed-{vehicle_id}")
    for vehicle_id in cavs:
        ledger.create_wallet(vehicle_id, is_human=False)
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
            timings.time("record_assessments", ledger.record_assessments, period_id, k,
                         global_cost, rows)  # fmt: skip
        timings.time("close_period", ledger.close_period, period_id)
        tolls_settled += len(members)
    return tolls_settled


def _row(vehicle_id: str, rng: random.Random) -> AssessmentRow:
    compliance = 1.0 if rng.random() < 0.6 else rng.random()
    return AssessmentRow(vehicle_id, rng.uniform(0, 0.2), compliance, compliance, 0.5,
                         (1 - compliance) * 3)  # fmt: skip


def run(url: str, backend: str, work: Workload) -> dict[str, Any]:
    ledger = create_ledger(url)
    timings = Timings()
    rng = random.Random(42)
    try:
        tolls_settled = run_periods(ledger, work, timings, rng)
        for i in range(work.top_ups):
            timings.time("top_up", ledger.top_up, "h0", 1, f"bench-t{i}")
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
    every = [s for samples in timings.samples_s.values() for s in samples]
    return {
        "backend": backend,
        "workload": work.__dict__,
        "settled_tolls_per_s": tolls_settled / timings.total_s("open_period", "close_period"),
        "assessments_per_s": rows / timings.total_s("record_assessments"),
        "transfers_per_s": work.top_ups / timings.total_s("top_up"),
        "p50_ms": percentile_ms(every, 50),
        "p99_ms": percentile_ms(every, 99),
        "latency_ms": {
            name: {"p50": percentile_ms(s, 50), "p99": percentile_ms(s, 99), "calls": len(s)}
            for name, s in timings.samples_s.items()
        },
        "verify_clean": report.clean,
        "verify_s": verify_s,
        "journal_rows": report.journal_rows,
        "tokens_created_or_lost": abs(held - issued) + unbalanced,
    }


def print_table(result: dict[str, Any]) -> None:
    print(f"backend {result['backend']}  workload {result['workload']}")
    print(f"{'operation':<20}{'calls':>8}{'p50 ms':>10}{'p99 ms':>10}")
    for name, stats in result["latency_ms"].items():
        print(f"{name:<20}{stats['calls']:>8}{stats['p50']:>10.2f}{stats['p99']:>10.2f}")
    print(f"{'settled tolls/s':<28}{result['settled_tolls_per_s']:>12.0f}")
    print(f"{'assessments/s':<28}{result['assessments_per_s']:>12.0f}")
    print(f"{'single transfers/s':<28}{result['transfers_per_s']:>12.0f}")
    print(f"{'p50 / p99 ms (all calls)':<28}{result['p50_ms']:>6.2f} / {result['p99_ms']:.2f}")
    print(f"{'verify':<28}{'clean' if result['verify_clean'] else 'NOT CLEAN':>12}"
          f"  ({result['journal_rows']} rows, {result['verify_s']:.2f} s)")  # fmt: skip
    print(f"{'tokens created or lost':<28}{result['tokens_created_or_lost']:>12}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller run (under a minute)")
    parser.add_argument("--database-url", help="sqlite:///FILE or postgresql+psycopg://...")
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    args = parser.parse_args(argv)
    try:
        with database(args.database_url) as (url, backend):
            result = run(url, backend, QUICK if args.quick else FULL)
    except (LedgerError, OSError) as exc:
        print(f"bench/ledger.py: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    result["quick"] = args.quick
    print_table(result)
    args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    ok = result["verify_clean"] and result["tokens_created_or_lost"] == 0
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(main())
