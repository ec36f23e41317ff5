"""Group commit: the single transfers of concurrent callers in one call (``ledger.combine``).

On PostgreSQL, ``ledger_apply_each`` answers a run of independent transfers in one call.
Each must come out as if it had been its own call: the same result or error, and the
same rows, hashes and sequence numbers, as the SQLite path gives for the same transfers
one at a time. Under real concurrency the combiner must carry several callers in one
call and lose or invent no token.
"""

from __future__ import annotations

import random
import threading
from pathlib import Path
from typing import Any

import pytest

from ledger.combine import Combiner, _Slot
from ledger.errors import InsufficientFunds, StoreError, Unavailable
from ledger.pg_path import PostgresPath
from ledger.schemas import TransferOrder
from ledger.service import ISSUANCE, Ledger
from tests.databases import FakeClock
from tests.ledger.test_ledger_agreement import dump, ledger_on

KINDS = ("single", "single", "pending", "post", "void")


def random_groups(seed: int, groups: int, keys: int = 80) -> list[list[TransferOrder]]:
    """Runs of transfers over a few ids, so that replays, conflicts, overdrafts, posts
    of a pending made earlier in the same run, and unknown accounts all happen."""
    rng = random.Random(seed)
    accounts = [f"wallet:v{i}" for i in range(4)] + [ISSUANCE, "wallet:nobody"]
    found = []
    for _ in range(groups):
        group = []
        for _ in range(rng.randint(1, 8)):
            kind = rng.choice(KINDS)
            key = f"k{rng.randrange(keys)}"
            if kind in ("single", "pending"):
                debit, credit = rng.sample(accounts, 2)
                if rng.random() < 0.5 and credit != ISSUANCE:
                    debit = ISSUANCE
                timeout = rng.choice([None, None, 1.0]) if kind == "pending" else None
                amount = rng.choice([1, 5, 40, 300])
                group.append(TransferOrder(key, kind, debit, credit, amount, timeout_s=timeout))
            else:
                amount = rng.choice([None, 1, 3]) if kind == "post" else None
                group.append(
                    TransferOrder(
                        key, kind, pending_id=f"k{rng.randrange(keys)}", amount_tokens=amount
                    )
                )
        found.append(group)
    return found


def outcome(result: Any) -> tuple[Any, ...]:
    if isinstance(result, BaseException):
        return ("error", type(result).__name__, getattr(result, "field", None))
    return ("ok", result)


def play(
    ledger: Ledger, clock: FakeClock, groups: list[list[TransferOrder]], combined: bool
) -> list[tuple[Any, ...]]:
    for vehicle in ("v0", "v1", "v2", "v3"):
        ledger.create_wallet(vehicle)
    log = []
    for group in groups:
        if combined:
            assert isinstance(ledger._backend, PostgresPath)
            results = ledger._backend.apply_each(group, ledger._now_us())
        else:
            results = []
            for item in group:
                try:
                    results.append(ledger._one(item))
                except StoreError as exc:
                    results.append(exc)
        log += [outcome(r) for r in results]
        clock.now += 0.4
    return log


@pytest.mark.parametrize(("seed", "keys"), [(1, 80), (2, 80), (3, 80), (4, 400), (5, 400)])
def test_a_combined_call_gives_what_each_call_alone_gives(
    tmp_path: Path, seed: int, keys: int
) -> None:
    """Few keys: replays and clashes; many: mostly new transfers (the set-wise path)."""
    groups = random_groups(seed, 40, keys)
    with ledger_on("sqlite", tmp_path) as (ledger, clock):
        alone = play(ledger, clock, groups, combined=False)
        alone_rows = dump(ledger.engine)
    with ledger_on("postgresql", tmp_path) as (ledger, clock):
        combined = play(ledger, clock, groups, combined=True)
        combined_rows = dump(ledger.engine)
        assert ledger.verify().clean
    kinds = {o[1] for o in alone if o[0] == "error"}
    assert {"InsufficientFunds", "NotFound", "IdempotencyConflict"} <= kinds, kinds
    assert sum(o[0] == "ok" for o in alone) > 25
    for index, (one, each) in enumerate(zip(alone, combined, strict=True)):
        assert one == each, f"transfer {index}"
    for table in alone_rows:
        assert alone_rows[table] == combined_rows[table], table


def test_concurrent_callers_share_calls_and_keep_every_token(tmp_path: Path) -> None:
    """8 threads of single transfers between 6 wallets with little in them."""
    threads, per_thread, wallets = 8, 60, 6
    with ledger_on("postgresql", tmp_path) as (ledger, _):
        for i in range(wallets):
            ledger.create_wallet(f"w{i}")
            ledger.top_up(f"w{i}", 50, transfer_id=f"seed-{i}")
        made: list[tuple[str, str, int]] = []
        refused: list[str] = []
        lock = threading.Lock()
        start = threading.Barrier(threads)

        def caller(index: int) -> None:
            rng = random.Random(index)
            start.wait()
            for n in range(per_thread):
                a, b = rng.sample(range(wallets), 2)
                amount = rng.randint(1, 30)
                try:
                    ledger.transfer(f"t{index}-{n}", f"wallet:w{a}", f"wallet:w{b}", amount)
                except InsufficientFunds:
                    with lock:
                        refused.append(f"t{index}-{n}")
                    continue
                with lock:
                    made.append((f"w{a}", f"w{b}", amount))

        workers = [threading.Thread(target=caller, args=(i,)) for i in range(threads)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        assert isinstance(ledger._backend, PostgresPath)
        combiner = ledger._backend.combiner
        assert len(made) + len(refused) == threads * per_thread
        assert combiner.largest > 1 and combiner.calls < combiner.items
        expected = {f"w{i}": 50 for i in range(wallets)}
        for debit, credit, amount in made:
            expected[debit] -= amount
            expected[credit] += amount
        balances = {w: ledger.get_wallet(w).posted_balance_tokens for w in expected}
        assert balances == expected and min(balances.values()) >= 0
        assert ledger.verify().clean


def test_one_caller_alone_is_one_call_of_one() -> None:
    calls: list[Any] = []
    combiner: Combiner[int, int] = Combiner(
        lambda x: calls.append(("one", x)) or x * 2, lambda xs: calls.append(("each", xs)) or []
    )
    assert [combiner.submit(1), combiner.submit(2)] == [2, 4]
    assert calls == [("one", 1), ("one", 2)] and combiner.largest == 1


def test_callers_waiting_together_go_in_one_call_each_with_its_own_answer() -> None:
    """While one call is in flight the others wait; the next leader takes all of them,
    and an item's error reaches only its own caller."""
    in_flight, release = threading.Event(), threading.Event()

    def one(x: int) -> int:
        in_flight.set()
        release.wait(5)
        return x

    each_calls: list[list[int]] = []

    def each(xs: Any) -> list[int | BaseException]:
        each_calls.append(list(xs))
        return [InsufficientFunds("no") if x == 13 else x * 10 for x in xs]

    combiner: Combiner[int, int] = Combiner(one, each)
    answers: dict[int, Any] = {}

    def call(x: int) -> None:
        try:
            answers[x] = combiner.submit(x)
        except StoreError as exc:
            answers[x] = exc

    first = threading.Thread(target=call, args=(0,))
    first.start()
    assert in_flight.wait(5)
    others = [threading.Thread(target=call, args=(x,)) for x in (11, 12, 13)]
    for thread in others:
        thread.start()
    while len(combiner._waiting) < 3:  # all three queued behind the call in flight
        threading.Event().wait(0.001)
    release.set()
    for thread in [first, *others]:
        thread.join(5)
    assert answers[0] == 0 and answers[11] == 110 and answers[12] == 120
    assert isinstance(answers[13], InsufficientFunds)
    assert [sorted(c) for c in each_calls] == [[11, 12, 13]]
    assert combiner.calls == 2 and combiner.items == 4 and combiner.largest == 3


def test_a_failure_of_the_whole_call_reaches_every_caller_in_it() -> None:
    def each(xs: Any) -> list[int | BaseException]:
        raise Unavailable("database unavailable")

    combiner: Combiner[int, int] = Combiner(lambda x: x, each)
    batch: list[_Slot[int, int]] = [_Slot(1), _Slot(2)]  # two callers waiting together
    combiner._run(batch)
    assert all(isinstance(s.error, Unavailable) and s.done for s in batch)
