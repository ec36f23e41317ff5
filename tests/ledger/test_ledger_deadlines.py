"""Deadlines hold (periods and pending transfers), conflicts name the field, and an
account's history gives the balance after each entry. On SQLite and PostgreSQL."""

from __future__ import annotations

import pytest

from ledger.errors import IdempotencyConflict, PendingExpired, PeriodClosed, PeriodExpired
from ledger.schemas import AssessmentRow
from ledger.service import Ledger


def row(vehicle_id: str, compliance: float) -> AssessmentRow:
    return AssessmentRow(vehicle_id, 0.0, compliance, compliance, 0.5, 1 - compliance)


def available(ledger: Ledger, vehicle_id: str) -> int:
    return ledger.get_wallet(vehicle_id).available_tokens


def test_a_period_past_its_deadline_takes_no_charge(ledger: Ledger, fund, clock) -> None:
    fund({"h1": 100})
    ledger.open_period("p1", {"h1": 50}, timeout_s=10)
    first = ledger.record_assessments("p1", 1, 0.1, [row("h1", 0.0)])
    clock.now += 10
    with pytest.raises(PeriodExpired):
        ledger.record_assessments("p1", 2, 0.1, [row("h1", 0.0)])
    # a replay of a tick stored in time still answers as the first time
    assert ledger.record_assessments("p1", 1, 0.1, [row("h1", 0.0)]) == first
    assert issubclass(PeriodExpired, PeriodClosed)
    assert ledger.verify().clean


def test_closing_an_overdue_period_expires_it_to_a_full_refund(ledger: Ledger, fund, clock) -> None:
    fund({"h1": 100, "h2": 100})
    ledger.open_period("p1", {"h1": 50, "h2": 30}, timeout_s=10)
    ledger.record_assessments("p1", 1, 0.1, [row("h1", 0.0), row("h2", 0.5)])
    clock.now += 11
    settlement = ledger.close_period("p1")
    assert settlement.status == "expired"
    assert settlement.refunded_tokens == {"h1": 50, "h2": 30}
    assert settlement.charged_tokens == {"h1": 0, "h2": 0} and settlement.pool_tokens == 0
    assert available(ledger, "h1") == 100 and available(ledger, "h2") == 100
    assert ledger.close_period("p1") == settlement  # closing again: the same answer
    assert ledger.get_transfer("p1:expire:h1").kind == "expire"
    assert ledger.get_account("pool").posted_balance_tokens == 0
    assert ledger.verify().clean


def test_the_scheduler_expires_periods_and_pending_transfers(ledger: Ledger, fund, clock) -> None:
    fund({"h1": 100, "h2": 0})
    ledger.open_period("p1", {"h1": 30}, timeout_s=5)
    ledger.create_pending("r1", "wallet:h1", "wallet:h2", 20, timeout_s=3)
    ledger.create_pending("r2", "wallet:h1", "wallet:h2", 10)  # no deadline
    assert available(ledger, "h1") == 40
    assert ledger.expire_due().period_ids == [] and ledger.expire_due().pending_ids == []
    clock.now += 3
    with pytest.raises(PendingExpired):
        ledger.post_pending("p-1", "r1")
    with pytest.raises(PendingExpired):
        ledger.void_pending("v-1", "r1")
    assert ledger.expire_due().pending_ids == ["r1"]
    assert available(ledger, "h1") == 60
    with pytest.raises(PendingExpired):  # expired, not "resolved before"
        ledger.post_pending("p-1", "r1")
    clock.now += 2
    due = ledger.expire_due()
    assert due.period_ids == ["p1"] and due.pending_ids == []
    assert available(ledger, "h1") == 90
    assert ledger.get_transfer("r1:expire").amount_tokens == 20
    assert ledger.expire_due() == type(due)([], [])
    ledger.post_pending("p-2", "r2")  # a pending transfer without deadline never expires
    assert ledger.get_wallet("h2").posted_balance_tokens == 10
    report = ledger.verify()
    assert report.clean, report.mismatches


def test_a_pending_transfer_resolves_before_its_deadline(ledger: Ledger, fund, clock) -> None:
    fund({"h1": 100, "h2": 0})
    pending = ledger.create_pending("r1", "wallet:h1", "wallet:h2", 20, timeout_s=3)
    assert pending.expires_at_us == pending.created_at_us + 3_000_000
    clock.now += 2.999
    ledger.post_pending("p1", "r1", 5)
    clock.now += 10
    assert ledger.expire_due().pending_ids == []
    assert available(ledger, "h1") == 95 and available(ledger, "h2") == 5
    assert ledger.verify().clean


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda lg: lg.top_up("h1", 11, "t1"), "amount_tokens"),
        (lambda lg: lg.top_up("h2", 10, "t1"), "credit_account"),
        (lambda lg: lg.transfer("t1", "wallet:h2", "wallet:h1", 10), "debit_account"),
        (lambda lg: lg.create_pending("t1", "issuance", "wallet:h1", 10), "kind"),
        (
            lambda lg: lg.create_pending("r1", "wallet:h1", "wallet:h2", 5, timeout_s=9),
            "timeout_us",
        ),
        (lambda lg: lg.post_pending("t1", "r1"), "kind"),
        (lambda lg: lg.open_period("p1", {"h1": 5, "h2": 4}), "toll_tokens of h2"),
        (lambda lg: lg.open_period("p1", {"h1": 5}), "participants"),
        (
            lambda lg: lg.record_assessments("p1", 1, 0.3, [row("h1", 1.0), row("h2", 0.5)]),
            "global_cost",
        ),
        (
            lambda lg: lg.record_assessments("p1", 1, 0.2, [row("h1", 1.0), row("h2", 0.6)]),
            "compliance of h2",
        ),
        (lambda lg: lg.record_assessments("p1", 1, 0.2, [row("h1", 1.0)]), "participants"),
        (lambda lg: lg.create_wallet("h1", is_human=False), "is_human"),
    ],
)
def test_an_idempotency_conflict_names_the_field(ledger: Ledger, fund, call, field) -> None:
    fund({"h1": 100, "h2": 10})
    ledger.top_up("h1", 10, "t1")
    ledger.create_pending("r1", "wallet:h1", "wallet:h2", 5, timeout_s=10)
    ledger.open_period("p1", {"h1": 5, "h2": 3})
    ledger.record_assessments("p1", 1, 0.2, [row("h1", 1.0), row("h2", 0.5)])
    with pytest.raises(IdempotencyConflict) as caught:
        call(ledger)
    assert caught.value.field == field


def test_account_history_gives_the_balance_after_each_entry(ledger: Ledger, fund) -> None:
    fund({"h1": 100, "h2": 0})
    ledger.create_pending("r1", "wallet:h1", "wallet:h2", 30)
    ledger.post_pending("p1", "r1", 12)
    ledger.transfer("m1", "wallet:h2", "wallet:h1", 2)
    ledger.open_period("q1", {"h1": 40})
    ledger.record_assessments("q1", 1, 0.0, [row("h1", 0.5)])
    ledger.close_period("q1")
    history = ledger.wallet_history("h1").items
    assert [
        (e.transfer_id, e.side, e.balance_after_tokens, e.available_after_tokens) for e in history
    ] == [
        ("fund-h1", "credit", 100, 100),
        ("r1", "debit", 100, 70),
        ("p1", "debit", 88, 88),
        ("m1", "credit", 90, 90),
        ("q1:commit:h1", "debit", 90, 50),
        ("q1:post:h1", "debit", 88, 88),
    ]
    assert ledger.wallet_history("h2").items[-1].balance_after_tokens == 10
    last = ledger.get_wallet("h1")
    assert history[-1].balance_after_tokens == last.posted_balance_tokens
    assert history[-1].available_after_tokens == last.available_tokens
