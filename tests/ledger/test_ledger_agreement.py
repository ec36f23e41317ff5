"""SQLite's Python path and PostgreSQL's functions agree, row for row.

The same operations (a scripted tour of every write, and random sequences with errors,
replays, conflicts, deadlines and seals) run on a fresh SQLite file and a fresh
PostgreSQL schema; every result or error (class and differing field) must be the same,
and so must every row of every ledger table, hashes and sequence numbers included
(only the transaction numbers differ: SQLite counts, PostgreSQL uses its own ids).
"""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy import Engine, select, text

from db.base import Base
from db.engine import make_engine
from ledger.errors import StoreError
from ledger.models import (
    Account,
    Assessment,
    Block,
    ChainHead,
    PendingTimeout,
    Period,
    PeriodToll,
    Transfer,
)
from ledger.rules import ChargeRule
from ledger.schemas import AssessmentRow, TransferOrder
from ledger.service import Ledger
from tests.databases import FakeClock, fresh_database

IGNORED = {
    "ledger_transfers": {"tx_id"},
    "ledger_assessments": {"tx_id"},
    "ledger_blocks": {"tx_from", "tx_to", "pending_txs"},
    "ledger_chain_head": {"seq", "tx", "tx_to", "pending_txs"},  # SQLite's counters
}
TABLES = (Account, Transfer, Assessment, Period, PeriodToll, PendingTimeout, Block, ChainHead)


@contextmanager
def ledger_on(backend: str, folder: Path) -> Iterator[tuple[Ledger, FakeClock]]:
    with fresh_database(backend, folder) as url:
        engine = make_engine(url)
        try:
            Base.metadata.create_all(engine)
            clock = FakeClock()
            ledger = Ledger(engine, clock=clock)
            ledger.setup()
            yield ledger, clock
        finally:
            engine.dispose()


def dump(engine: Engine) -> dict[str, list[dict[str, Any]]]:
    tables: dict[str, list[dict[str, Any]]] = {}
    with engine.connect() as conn:
        for model in TABLES:
            table = model.__table__
            keys = [c for c in table.primary_key.columns]
            rows = conn.execute(select(table).order_by(*keys)).mappings()
            skip = IGNORED.get(table.name, set())
            tables[table.name] = [{k: v for k, v in row.items() if k not in skip} for row in rows]
    return tables


def outcome(call: Callable[[], Any]) -> tuple[Any, ...]:
    try:
        result = call()
    except StoreError as exc:
        cause = exc.cause if hasattr(exc, "cause") else None
        return (
            "error",
            type(exc).__name__,
            getattr(exc, "field", None),
            getattr(exc, "index", None),
            type(cause).__name__ if cause else None,
        )
    if dataclasses.is_dataclass(result) and not isinstance(result, type):
        fields = dataclasses.asdict(result)
        fields.pop("pending_txs", None)  # other sessions' running transactions, on PostgreSQL
        return ("ok", fields)
    if isinstance(result, list):
        return ("ok", [dataclasses.asdict(r) for r in result])
    return ("ok", result)


def row(vehicle_id: str, compliance: float, cost: float = 0.1) -> AssessmentRow:
    return AssessmentRow(vehicle_id, cost, compliance, compliance, 0.5, 1 - compliance)


def tour(ledger: Ledger, clock: FakeClock) -> list[tuple[Any, ...]]:
    """Every write operation, its replays, conflicts and refusals."""
    steps: list[Callable[[], Any]] = [
        lambda: ledger.create_wallet("h1"),
        lambda: ledger.create_wallet("h2"),
        lambda: ledger.create_wallet("h3"),
        lambda: ledger.create_wallet("c1", is_human=False),
        lambda: ledger.create_wallet("h1", is_human=False),
        lambda: ledger.top_up("h1", 500, "t1"),
        lambda: ledger.top_up("h2", 300, "t2"),
        lambda: ledger.top_up("h3", 40, "t3"),
        lambda: ledger.top_up("h1", 500, "t1"),
        lambda: ledger.top_up("h1", 501, "t1"),
        lambda: ledger.top_up("ghost", 5, "t4"),
        lambda: ledger.transfer("m1", "wallet:h1", "wallet:h2", 25),
        lambda: ledger.transfer("m1", "wallet:h1", "wallet:h3", 25),
        lambda: ledger.transfer("m2", "wallet:h3", "wallet:h1", 41),
        lambda: ledger.create_pending("r1", "wallet:h2", "wallet:h3", 60),
        lambda: ledger.create_pending("r2", "wallet:h2", "wallet:h3", 30, timeout_s=10),
        lambda: ledger.create_pending("r2", "wallet:h2", "wallet:h3", 30, timeout_s=11),
        lambda: ledger.post_pending("p1", "r1", 20),
        lambda: ledger.post_pending("p1", "r1", 20),
        lambda: ledger.post_pending("p1", "r1", 21),
        lambda: ledger.void_pending("v1", "r1"),
        lambda: ledger.post_pending("p2", "r9"),
        lambda: ledger.post_pending("p3", "t1"),
        lambda: ledger.seal(),
        lambda: ledger.open_period("A", {"h1": 50, "h2": 40, "h3": 20, "c1": 30}),
        lambda: ledger.open_period("A", {"h1": 50, "h2": 40, "h3": 20, "c1": 30}),
        lambda: ledger.open_period("A", {"h1": 50, "h2": 41, "h3": 20, "c1": 30}),
        lambda: ledger.open_period("A", {"h1": 50, "h2": 40}),
        lambda: ledger.open_period("B", {"h1": 10, "ghost": 1}),
        lambda: ledger.open_period("B", {"h3": 10_000}),
        lambda: ledger.open_period(
            "R",
            {"h1": 30, "h2": 30},
            redistribute=True,
            rule=ChargeRule(0.3, 2.0, 0.5),
            timeout_s=100,
        ),
        lambda: ledger.record_assessments(
            "A", 1, 0.2, [row("h1", 1.0), row("h2", 0.3), row("h3", 0.0), row("c1", 0.5)]
        ),
        lambda: ledger.record_assessments(
            "A", 1, 0.2, [row("h1", 1.0), row("h2", 0.3), row("h3", 0.0), row("c1", 0.5)]
        ),
        lambda: ledger.record_assessments("A", 1, 0.3, [row("h1", 1.0)]),
        lambda: ledger.record_assessments(
            "A", 1, 0.2, [row("h1", 1.0), row("h2", 0.4), row("h3", 0.0), row("c1", 0.5)]
        ),
        lambda: ledger.record_assessments("A", 0, 0.2, [row("h1", 1.0)]),
        lambda: ledger.record_assessments("A", 2, 0.2, [row("stranger", 1.0)]),
        lambda: ledger.record_assessments(
            "R", 1, -0.0, [row("h1", 0.25, 0.7), row("h2", 0.9, -0.3)]
        ),
        # a trip: two maneuvers number their ticks from 0 in one period
        lambda: ledger.record_assessments("R", 0, 0.1, [row("h1", 0.5)], maneuver_id="m-1"),
        lambda: ledger.record_assessments(
            "R", 0, 0.1, [row("h1", 0.5), row("h2", 0.2)], maneuver_id="m-2"
        ),
        lambda: ledger.record_assessments("R", 0, 0.1, [row("h1", 0.5)], maneuver_id="m-1"),
        lambda: ledger.record_assessments("R", 0, 0.2, [row("h1", 0.5)], maneuver_id="m-1"),
        lambda: ledger.record_assessments("R", 2, 0.1, [row("h1", 0.1)], maneuver_id="m-1"),
        lambda: ledger.record_assessments("R", 1, 0.1, [row("h1", 0.1)], maneuver_id="m-1"),
        lambda: ledger.controller_state("R"),
        lambda: ledger.controller_history("R", limit=1),
        lambda: ledger.transfer_batch(
            [
                TransferOrder("b1", "pending", "wallet:h1", "wallet:h2", 15),
                TransferOrder("b2", "post", pending_id="b1", amount_tokens=5),
                TransferOrder("b3", "single", "issuance", "wallet:h3", 9),
            ]
        ),
        # a failed batch (its first transfer fails: a later one would leave a gap in
        # PostgreSQL's sequence, which verify allows and test_ledger_batches covers)
        lambda: ledger.transfer_batch(
            [
                TransferOrder("b5", "single", "wallet:h3", "wallet:h1", 10_000),
                TransferOrder("b4", "single", "wallet:h3", "wallet:h1", 1),
            ]
        ),
        lambda: ledger.close_period("A"),
        lambda: ledger.close_period("A"),
        lambda: ledger.record_assessments("A", 2, 0.2, [row("h1", 1.0)]),
        lambda: ledger.expire_period("A"),
        lambda: ledger.close_period("R"),
        lambda: ledger.seal(),
        lambda: ledger.open_period("L", {"h1": 20, "h2": 20}, timeout_s=5),
        lambda: ledger.record_assessments("L", 1, 0.1, [row("h1", 0.0), row("h2", 0.5)]),
    ]
    log = [outcome(step) for step in steps]
    clock.now += 6  # past L's deadline and r2's
    late: list[Callable[[], Any]] = [
        lambda: ledger.record_assessments("L", 2, 0.1, [row("h1", 0.0)]),
        lambda: ledger.post_pending("p4", "r2"),
        lambda: ledger.void_pending("v2", "r2"),
        lambda: ledger.create_pending("r3", "wallet:h1", "wallet:h2", 7, timeout_s=1),
        lambda: ledger.close_period("L"),
        lambda: ledger.close_period("L"),
        lambda: ledger.expire_due(),
    ]
    log += [outcome(step) for step in late]
    clock.now += 2
    log += [outcome(ledger.expire_due), outcome(ledger.expire_due), outcome(ledger.seal)]
    log += [outcome(lambda: ledger.wallet_history("h1", limit=1000)), outcome(ledger.verify)]
    return log


def random_ops(ledger: Ledger, clock: FakeClock, seed: int, count: int) -> list[tuple[Any, ...]]:
    """``count`` random operations over a few keys, so that replays and clashes happen."""
    rng = random.Random(seed)
    vehicles = ["v0", "v1", "v2", "v3", "c0"]
    log = [outcome(lambda v=v: ledger.create_wallet(v, is_human=v != "c0")) for v in vehicles]
    ticks: dict[tuple[str, str], int] = {}
    for _ in range(count):
        log.append(outcome(random_op(ledger, clock, rng, vehicles, ticks)))
    log.append(outcome(ledger.verify))
    return log


def random_op(
    ledger: Ledger,
    clock: FakeClock,
    rng: random.Random,
    vehicles: list[str],
    ticks: dict[tuple[str, str], int],
) -> Callable[[], Any]:
    choice = rng.randrange(11)
    a, b = rng.sample(vehicles, 2)
    key = f"k{rng.randrange(12)}"
    other = f"k{rng.randrange(12)}"
    amount = rng.choice([1, 5, 20, 60, 200])
    period = rng.choice(["P0", "P1", "P2"])
    if choice == 0:
        return lambda: ledger.top_up(a, amount, key)
    if choice == 1:
        return lambda: ledger.transfer(key, f"wallet:{a}", f"wallet:{b}", amount)
    if choice == 2:
        timeout = rng.choice([None, 1.0, 30.0])
        return lambda: ledger.create_pending(
            key, f"wallet:{a}", f"wallet:{b}", amount, timeout_s=timeout
        )
    if choice == 3:
        part = rng.choice([None, 1, 5])
        return lambda: ledger.post_pending(key, other, part)
    if choice == 4:
        return lambda: ledger.void_pending(key, other)
    if choice == 5:
        tolls = {v: rng.choice([0, 10, 35]) for v in rng.sample(vehicles, 3)}
        timeout_s, shared = rng.choice([3.0, 60.0]), rng.random() < 0.5
        return lambda: ledger.open_period(period, tolls, timeout_s=timeout_s, redistribute=shared)
    if choice in (6, 7):
        maneuver = rng.choice(["", "m-1", "m-2"])  # a period is a trip of maneuvers
        k = ticks.get((period, maneuver), 0) + rng.choice([0, 1, 1, 2])
        ticks[(period, maneuver)] = max(k, ticks.get((period, maneuver), 0))
        rows = [
            row(v, rng.choice([1.0, 0.0, 0.5, rng.random()]), rng.uniform(-1, 1))
            for v in rng.sample(vehicles, rng.randint(1, 3))
        ]
        cost = rng.random()
        return lambda: ledger.record_assessments(period, k, cost, rows, maneuver_id=maneuver)
    if choice == 8:
        return lambda: ledger.close_period(period)
    if choice == 9:
        limit = rng.randint(1, 3)
        return lambda: ledger.expire_due(limit=limit)
    clock.now += rng.choice([0.5, 2.0])
    return ledger.seal


def play_both(tmp_path: Path, script: Callable[[Ledger, FakeClock], list[Any]]) -> None:
    results = {}
    for backend in ("sqlite", "postgresql"):
        with ledger_on(backend, tmp_path) as (ledger, clock):
            log = script(ledger, clock)
            results[backend] = (log, dump(ledger.engine))
    (lite_log, lite_rows), (pg_log, pg_rows) = results["sqlite"], results["postgresql"]
    for index, (lite, pg) in enumerate(zip(lite_log, pg_log, strict=True)):
        assert lite == pg, f"operation {index}"
    for table in lite_rows:
        assert lite_rows[table] == pg_rows[table], table
    assert lite_log[-1][1]["clean"] is True


def test_every_operation_gives_the_same_rows_on_both_databases(tmp_path: Path) -> None:
    play_both(tmp_path, tour)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_random_operations_give_the_same_rows_on_both_databases(tmp_path: Path, seed: int) -> None:
    play_both(tmp_path, lambda ledger, clock: random_ops(ledger, clock, seed, 150))


@settings(max_examples=300)
@given(
    toll=st.integers(0, 10**15),
    charged_share=st.floats(0, 1),
    compliance=st.floats(0, 1) | st.sampled_from([1 - 2**-52, 1 - 2**-40, 0.999999]),
    cost=st.floats(-1e15, 1e15) | st.floats(-1e-300, 1e-300),
    fraction=st.floats(0, 1),
    exponent=st.floats(1e-3, 100),
    weight=st.floats(0, 1e6) | st.floats(0, 1e-300),
)
def test_the_charge_rule_in_sql_is_the_python_rule(
    postgres_connection: Any, toll, charged_share, compliance, cost, fraction, exponent, weight
) -> None:
    rule = ChargeRule(fraction, exponent, weight)
    charged = int(toll * charged_share)
    expected = rule.charge_tokens(toll, charged, compliance + 0.0, cost + 0.0)
    found = postgres_connection.execute(
        text("SELECT ledger_charge_tokens(:t, :c, :m, :i, :f, :x, :w)"),
        {
            "t": toll,
            "c": charged,
            "m": compliance,
            "i": cost,
            "f": fraction,
            "x": exponent,
            "w": weight,
        },
    ).scalar_one()
    assert found == expected


@pytest.fixture(scope="module")
def postgres_connection(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with ledger_on("postgresql", tmp_path_factory.mktemp("charge")) as (ledger, _):
        with ledger.engine.connect() as conn:
            yield conn
