"""Linked batches are all or nothing, and writers on different accounts do not wait."""

from __future__ import annotations

import threading

import pytest
from sqlalchemy import text

from ledger.errors import (
    AlreadyResolved,
    BatchFailed,
    IdempotencyConflict,
    InsufficientFunds,
    InvalidInput,
    NotFound,
)
from ledger.schemas import AssessmentRow, TransferOrder
from ledger.service import Ledger


def test_a_batch_applies_in_order_and_all_or_nothing(ledger: Ledger, fund) -> None:
    fund({"h1": 100, "h2": 0, "h3": 0})
    batch = [
        TransferOrder("b1", "pending", "wallet:h1", "wallet:h2", 60),
        TransferOrder("b2", "post", pending_id="b1", amount_tokens=25),
        TransferOrder("b3", "single", "wallet:h2", "wallet:h3", 25),
    ]
    first = ledger.transfer_batch(batch)
    assert [t.id for t in first] == ["b1", "b2", "b3"]
    assert ledger.transfer_batch(batch) == first  # the whole call is a replay
    failing = [
        TransferOrder("c1", "single", "wallet:h1", "wallet:h2", 10),
        TransferOrder("c2", "single", "wallet:h3", "wallet:h1", 26),
        TransferOrder("c3", "single", "wallet:h1", "wallet:h2", 10),
    ]
    with pytest.raises(BatchFailed) as caught:
        ledger.transfer_batch(failing)
    assert caught.value.index == 1 and isinstance(caught.value.cause, InsufficientFunds)
    assert "account wallet:h3 would be overdrawn by 1 tokens" in str(caught.value.cause)
    with pytest.raises(BatchFailed) as caught:
        ledger.transfer_batch([batch[0], TransferOrder("b2", "void", pending_id="b1")])
    assert isinstance(caught.value.cause, IdempotencyConflict)
    assert caught.value.cause.field == "kind"
    with pytest.raises(BatchFailed) as caught:
        ledger.transfer_batch([failing[0], TransferOrder("c4", "void", pending_id="nope")])
    assert caught.value.index == 1 and isinstance(caught.value.cause, NotFound)
    with pytest.raises(BatchFailed) as caught:
        ledger.transfer_batch([failing[0], TransferOrder("c5", "post", pending_id="b1")])
    assert caught.value.index == 1 and isinstance(caught.value.cause, AlreadyResolved)
    assert [ledger.get_wallet(v).available_tokens for v in ("h1", "h2", "h3")] == [75, 0, 25]
    report = ledger.verify()
    assert report.clean, report.mismatches
    assert report.transfers == 1 + 3 + 0  # the funding and the first batch, nothing of c1


@pytest.mark.parametrize(
    "batch",
    [
        [],
        [TransferOrder("a", "single", "issuance", "wallet:h1", 1)] * 2,
        [TransferOrder("a", "expire", pending_id="x")],
        [TransferOrder("a", "void", pending_id="x", amount_tokens=1)],
        [TransferOrder("a", "single", "issuance", "wallet:h1", 1, timeout_s=5)],
        [TransferOrder("a", "pending", "issuance", "wallet:h1", 1, timeout_s=0)],
    ],
)
def test_malformed_batches_are_refused(ledger: Ledger, fund, batch) -> None:
    fund({"h1": 0})
    with pytest.raises(InvalidInput):
        ledger.transfer_batch(batch)


def test_writers_on_other_accounts_do_not_wait_for_a_locked_one(ledger: Ledger, fund) -> None:
    """PostgreSQL: while one transaction holds wallet h1, transfers between h2 and h3, a
    tick, and the sealer all go through; a transfer touching h1 waits for it."""
    if ledger.engine.dialect.name != "postgresql":
        pytest.skip("SQLite serializes every writer by design")
    fund({"h1": 100, "h2": 100, "h3": 0, "h4": 100})
    ledger.open_period("p1", {"h4": 10})
    holder = ledger.engine.connect()
    holder.begin()
    holder.execute(text("SELECT 1 FROM ledger_accounts WHERE code = 'wallet:h1' FOR UPDATE"))
    try:

        def others() -> None:
            ledger.transfer("x1", "wallet:h2", "wallet:h3", 5)
            ledger.record_assessments("p1", 1, 0.1, [AssessmentRow("h4", 0.0, 0.5, 0.5, 0.5, 1.0)])
            sealed.append(ledger.seal())

        sealed: list[object] = []
        free = threading.Thread(target=others)
        free.start()
        free.join(timeout=30)
        assert not free.is_alive() and sealed and sealed[0] is not None  # none waited for h1
        blocked = threading.Thread(target=ledger.transfer, args=("x2", "wallet:h1", "wallet:h3", 5))
        blocked.start()
        blocked.join(timeout=0.5)
        assert blocked.is_alive()  # waits for the holder of h1
    finally:
        holder.rollback()
        holder.close()
    blocked.join(timeout=10)
    assert not blocked.is_alive()
    assert ledger.get_transfer("x2").amount_tokens == 5
    assert ledger.verify().clean
