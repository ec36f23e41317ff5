"""8 concurrent worker processes x 1,000 mixed operations on hot and cold wallets.

Each worker opens, assesses, closes and expires its own periods, tops up,
moves tokens between wallets, and replays ids: its own and ids that every
worker uses with the same body at the same time. It also reserves tokens with a
deadline of a few milliseconds and races to post them while every worker runs the
expiry scheduler and the sealer. Afterwards: verify() is clean, every row is
sealed, no token was created or lost, no wallet is negative, and every
idempotency key had exactly one effect.
"""

from __future__ import annotations

import multiprocessing
import random
from dataclasses import dataclass, field

from sqlalchemy import func, select

from db.engine import make_engine
from ledger.errors import IdempotencyConflict, InsufficientFunds, PendingExpired
from ledger.models import Transfer
from ledger.schemas import AssessmentRow
from ledger.service import ISSUANCE, Ledger

WORKERS = 8
OPS_PER_WORKER = 1_000
HOT = ("hot-0", "hot-1")
SHARED_TOP_UPS = 40
SHARED_TOP_UP_TOKENS = 7


@dataclass
class WorkerLog:
    top_ups: dict[str, tuple[str, int]] = field(default_factory=dict)
    done: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    def count(self, name: str) -> None:
        self.done[name] = self.done.get(name, 0) + 1


class Worker:
    def __init__(self, ledger: Ledger, index: int) -> None:
        self.ledger = ledger
        self.index = index
        self.rng = random.Random(1000 + index)
        self.cold = [f"cold-{index}-{j}" for j in range(3)]
        self.open: dict[str, int] = {}  # period id -> last k
        self.members: dict[str, list[str]] = {}
        self.timed: list[str] = []
        self.periods = 0
        self.log = WorkerLog()

    def run(self) -> None:
        ops = [
            (self.top_up, 2),
            (self.shared_top_up, 2),
            (self.replay_top_up, 1),
            (self.open_period, 2),
            (self.assess, 5),
            (self.close, 2),
            (self.expire, 1),
            (self.move, 2),
            (self.timed_pending, 1),
            (self.post_timed, 1),
            (self.scheduler, 1),
        ]
        functions, weights = zip(*ops, strict=True)
        for i in range(OPS_PER_WORKER):
            operation = self.rng.choices(functions, weights)[0]
            try:
                operation(i)
                self.log.count(operation.__name__)
            except InsufficientFunds:
                self.log.count("insufficient")
            except PendingExpired:
                self.log.count("too_late")
            except Exception as exc:  # recorded, and the test fails on it
                self.log.errors.append(f"{operation.__name__}: {type(exc).__name__}: {exc}")

    def top_up(self, i: int) -> None:
        vehicle_id = self.rng.choice([*self.cold, *HOT])
        amount_tokens = self.rng.randint(1, 40)
        transfer_id = f"w{self.index}-t{i}"
        self.ledger.top_up(vehicle_id, amount_tokens, transfer_id)
        self.log.top_ups[transfer_id] = (vehicle_id, amount_tokens)

    def shared_top_up(self, i: int) -> None:
        j = self.rng.randrange(SHARED_TOP_UPS)
        self.ledger.top_up(HOT[j % 2], SHARED_TOP_UP_TOKENS, f"shared-{j}")

    def replay_top_up(self, i: int) -> None:
        if not self.log.top_ups:
            return
        transfer_id = self.rng.choice(sorted(self.log.top_ups))
        vehicle_id, amount_tokens = self.log.top_ups[transfer_id]
        transfer = self.ledger.get_transfer(transfer_id)
        assert self.ledger.top_up(vehicle_id, amount_tokens, transfer_id) == transfer
        try:
            self.ledger.top_up(vehicle_id, amount_tokens + 1, transfer_id)
        except IdempotencyConflict:
            return
        raise AssertionError("a replay with another body was accepted")

    def open_period(self, i: int) -> None:
        if len(self.open) >= 3:
            return
        period_id = f"w{self.index}-p{self.periods}"
        self.periods += 1
        members = [self.rng.choice(HOT), *self.rng.sample(self.cold, 2), "cav-0"]
        tolls = {vehicle_id: self.rng.randint(1, 60) for vehicle_id in members}
        first = self.ledger.open_period(period_id, tolls)
        if self.rng.random() < 0.3:
            assert self.ledger.open_period(period_id, tolls) == first
        self.open[period_id] = 0
        self.members[period_id] = members

    def assess(self, i: int) -> None:
        if not self.open:
            return
        period_id = self.rng.choice(sorted(self.open))
        k = self.open[period_id] + 1
        members = self.members[period_id]
        rows = [
            AssessmentRow(
                v,
                self.rng.random(),
                self.rng.choice([1.0, self.rng.random()]),
                self.rng.random(),
                self.rng.random(),
                self.rng.random(),
            )
            for v in members
        ]
        first = self.ledger.record_assessments(period_id, k, self.rng.random(), rows)
        assert first.charges_tokens.get("cav-0", 0) == 0
        self.open[period_id] = k

    def close(self, i: int) -> None:
        if self.open:
            period_id = self.rng.choice(sorted(self.open))
            settlement = self.ledger.close_period(period_id)
            assert "cav-0" not in settlement.charged_tokens  # CAVs commit nothing
            if self.rng.random() < 0.3:
                assert self.ledger.close_period(period_id) == settlement
            del self.open[period_id]

    def expire(self, i: int) -> None:
        if self.open:
            period_id = self.rng.choice(sorted(self.open))
            self.ledger.expire_period(period_id)
            del self.open[period_id]

    def timed_pending(self, i: int) -> None:
        source = self.rng.choice(self.cold)
        transfer_id = f"w{self.index}-r{i}"
        self.ledger.create_pending(
            transfer_id,
            f"wallet:{source}",
            f"wallet:{HOT[0]}",
            self.rng.randint(1, 10),
            timeout_s=self.rng.uniform(0.001, 0.05),
        )
        self.timed.append(transfer_id)

    def post_timed(self, i: int) -> None:
        if self.timed:
            self.ledger.post_pending(f"w{self.index}-q{i}", self.timed.pop(0))

    def scheduler(self, i: int) -> None:
        self.ledger.expire_due(limit=10)
        self.ledger.seal()

    def move(self, i: int) -> None:
        source = self.rng.choice(self.cold)
        target = self.rng.choice(HOT)
        self.ledger.transfer(
            f"w{self.index}-m{i}", f"wallet:{source}", f"wallet:{target}", self.rng.randint(1, 30)
        )


def run_worker(url: str, index: int, results: multiprocessing.Queue) -> None:
    """A worker process: its own engine, its own connections."""
    log = WorkerLog()
    try:
        engine = make_engine(url, pool_size=1)
        worker = Worker(Ledger(engine), index)
        log = worker.log
        worker.run()
        engine.dispose()
    except BaseException as exc:
        log.errors.append(f"worker {index} died: {type(exc).__name__}: {exc}")
    finally:
        results.put((index, log))


def test_concurrent_mixed_operations(ledger: Ledger, engine, database_url: str) -> None:
    for vehicle_id in HOT:
        ledger.create_wallet(vehicle_id)
        ledger.top_up(vehicle_id, 10_000, transfer_id=f"seed-{vehicle_id}")
    ledger.create_wallet("cav-0", is_human=False)
    workers = [Worker(ledger, index) for index in range(WORKERS)]
    for worker in workers:
        for vehicle_id in worker.cold:
            ledger.create_wallet(vehicle_id)
            ledger.top_up(vehicle_id, 200, transfer_id=f"seed-{vehicle_id}")
    seeded = 2 * 10_000 + WORKERS * 3 * 200
    context = multiprocessing.get_context("fork")
    results = context.Queue()
    processes = [
        context.Process(target=run_worker, args=(database_url, index, results))
        for index in range(WORKERS)
    ]
    for process in processes:
        process.start()
    for _ in processes:
        index, log = results.get(timeout=300)
        workers[index].log = log
    for process in processes:
        process.join(timeout=60)
        assert process.exitcode == 0

    errors = [error for worker in workers for error in worker.log.errors]
    assert errors == []
    done = [worker.log.done for worker in workers]
    assert all(d.get("close", 0) > 10 and d.get("assess", 0) > 100 for d in done), done

    assert sum(d.get("too_late", 0) + d.get("post_timed", 0) for d in done) > 0, done
    ledger.expire_due(limit=1000)
    ledger.seal()
    report = ledger.verify()
    assert report.clean, report.mismatches
    assert report.unsealed_rows == 0 and report.blocks > 1
    with engine.connect() as conn:
        ids = dict(conn.execute(select(Transfer.id, Transfer.amount_tokens)).all())
        shared = conn.execute(select(func.count()).where(Transfer.id.like("shared-%"))).scalar_one()
    # exactly one effect per key: every acknowledged top-up is there with its amount
    for worker in workers:
        for transfer_id, (_, amount_tokens) in worker.log.top_ups.items():
            assert ids[transfer_id] == amount_tokens
    assert 0 < shared <= SHARED_TOP_UPS
    issued = seeded + shared * SHARED_TOP_UP_TOKENS
    issued += sum(amount for w in workers for _, amount in w.log.top_ups.values())
    issuance = ledger.get_account(ISSUANCE)
    assert issuance.debits_posted_tokens - issuance.credits_posted_tokens == issued
    # zero tokens created or lost, no negative wallet
    totals = ledger.totals()
    assert totals["debits_posted_tokens"] == totals["credits_posted_tokens"]
    assert totals["debits_pending_tokens"] == totals["credits_pending_tokens"]
    held = 0
    for vehicle_id in [*HOT, "cav-0", *(v for w in workers for v in w.cold)]:
        wallet = ledger.get_wallet(vehicle_id)
        assert wallet.available_tokens >= 0
        held += wallet.posted_balance_tokens
    escrow, pool = ledger.get_account("escrow"), ledger.get_account("pool")
    held += escrow.posted_balance_tokens + pool.posted_balance_tokens
    assert held == issued
