"""Behaviour of the ledger service on SQLite and PostgreSQL."""

from __future__ import annotations

import math

import pytest
from sqlalchemy import select, text, update
from sqlalchemy.exc import IntegrityError

from db.engine import make_engine
from ledger import postings
from ledger.errors import (
    AlreadyResolved,
    CapacityExceeded,
    IdempotencyConflict,
    InsufficientFunds,
    InvalidInput,
    NotFound,
    OutOfOrder,
    PeriodClosed,
    Unavailable,
)
from ledger.journal import assessment_hash
from ledger.models import Account, Transfer
from ledger.queries import ASSESSMENT
from ledger.rules import ChargeRule
from ledger.schemas import AssessmentRow
from ledger.service import ESCROW, ISSUANCE, POOL, Ledger


def row(vehicle_id: str, compliance: float, individual_cost: float = 0.0) -> AssessmentRow:
    return AssessmentRow(vehicle_id, individual_cost, compliance, compliance, 0.5, 1 - compliance)


def available(ledger: Ledger, vehicle_id: str) -> int:
    return ledger.get_wallet(vehicle_id).available_tokens


def test_top_up_is_idempotent_and_conflicts_on_other_body(ledger: Ledger) -> None:
    ledger.create_wallet("h1")
    first = ledger.top_up("h1", 100, transfer_id="t-1")
    again = ledger.top_up("h1", 100, transfer_id="t-1")
    assert again == first
    assert available(ledger, "h1") == 100
    with pytest.raises(IdempotencyConflict):
        ledger.top_up("h1", 101, transfer_id="t-1")
    assert ledger.get_account(ISSUANCE).debits_posted_tokens == 100
    assert ledger.verify().clean


def test_counters_stop_at_the_capacity_with_a_clear_error(
    ledger: Ledger, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(postings, "MAX_COUNTER_TOKENS", 3 * 10**15)
    ledger.create_wallet("h1")
    for n in range(3):
        ledger.top_up("h1", 10**15, transfer_id=f"big-{n}")
    with pytest.raises(CapacityExceeded, match="would exceed"):
        ledger.top_up("h1", 1, transfer_id="one-more")
    assert available(ledger, "h1") == 3 * 10**15
    assert ledger.verify().clean


@pytest.mark.parametrize(
    ("tolls", "error", "message"),
    [
        ({"h2": 61, "h1": 61}, InsufficientFunds, "wallet:h1 would be overdrawn by 1 tokens"),
        ({"h1": 50, "h2": 40, "h3": 30}, CapacityExceeded, "escrow would exceed 100 tokens"),
        ({"h1": 50, "h2": 40, "h3": 70}, InsufficientFunds, "wallet:h3 would be overdrawn"),
        ({"h1": 50, "h2": 61, "h3": 30}, InsufficientFunds, "wallet:h2 would be overdrawn"),
        ({"h1": 50, "h2": 55, "h3": 70}, CapacityExceeded, "escrow would exceed 100 tokens"),
    ],
)
def test_a_period_is_refused_for_its_first_failing_commit(
    ledger: Ledger, fund, monkeypatch: pytest.MonkeyPatch, tolls, error, message
) -> None:
    """The commits are checked in vehicle order, each wallet before the escrow it fills
    (the same error on both databases), and a refused period writes nothing."""
    fund({"h1": 60, "h2": 60, "h3": 60})
    rows = ledger.verify().journal_rows
    monkeypatch.setattr(postings, "MAX_COUNTER_TOKENS", 100)
    with pytest.raises(error, match=message):
        ledger.open_period("p1", tolls)
    assert ledger.verify().journal_rows == rows
    with pytest.raises(NotFound):
        ledger.get_period("p1")


def test_wallet_creation_is_idempotent(ledger: Ledger) -> None:
    first = ledger.create_wallet("h1")
    assert ledger.create_wallet("h1") == first
    with pytest.raises(IdempotencyConflict):
        ledger.create_wallet("h1", is_human=False)
    with pytest.raises(NotFound):
        ledger.get_wallet("nobody")


@pytest.mark.parametrize(
    "call",
    [
        lambda lg: lg.top_up("h1", 0, transfer_id="t"),
        lambda lg: lg.top_up("h1", -5, transfer_id="t"),
        lambda lg: lg.top_up("h1", 1.5, transfer_id="t"),
        lambda lg: lg.top_up("h1", True, transfer_id="t"),
        lambda lg: lg.top_up("h1", 5, transfer_id=""),
        lambda lg: lg.top_up("h1", 5, transfer_id="has:colon"),
        lambda lg: lg.top_up("h 1", 5, transfer_id="t"),
        lambda lg: lg.open_period("p", {}),
        lambda lg: lg.open_period("p", {"h1": -1}),
        lambda lg: lg.record_assessments("p", -1, 0.0, [row("h1", 1.0)]),
        lambda lg: lg.record_assessments("p", 1, math.nan, [row("h1", 1.0)]),
        lambda lg: lg.record_assessments("p", 1, 0.0, [row("h1", 1.5)]),
        lambda lg: lg.record_assessments("p", 1, 0.0, [row("h1", 1.0), row("h1", 1.0)]),
        lambda lg: lg.record_assessments("p", 1, 0.0, [{"vehicle_id": "h1", "M_i": 1.0}]),
        lambda lg: lg.record_assessments("p", 1, 0.0, []),
        lambda lg: lg.wallet_entries("h1", limit=0),
        lambda lg: lg.wallet_entries("h1", limit=10_000),
    ],
)
def test_bad_input_raises_invalid_input(ledger: Ledger, call) -> None:
    ledger.create_wallet("h1")
    with pytest.raises(InvalidInput):
        call(ledger)
    assert ledger.verify().journal_rows == 0


def test_wallet_cannot_spend_what_it_does_not_have(ledger: Ledger, fund) -> None:
    fund({"h1": 30, "h2": 0})
    with pytest.raises(InsufficientFunds):
        ledger.transfer("x-1", "wallet:h1", "wallet:h2", 31)
    with pytest.raises(InsufficientFunds):
        ledger.open_period("p1", {"h1": 31})
    ledger.open_period("p1", {"h1": 20})
    with pytest.raises(InsufficientFunds):  # 10 left after the pending toll
        ledger.transfer("x-2", "wallet:h1", "wallet:h2", 11)
    ledger.transfer("x-3", "wallet:h1", "wallet:h2", 10)
    assert available(ledger, "h1") == 0
    assert available(ledger, "h2") == 10
    assert ledger.verify().clean


def test_database_constraint_refuses_an_overdraft(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 5})
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(
            update(Account).where(Account.code == "wallet:h1").values(debits_posted_tokens=6)
        )
    assert available(ledger, "h1") == 5


def test_unknown_accounts_and_periods_are_not_found(ledger: Ledger, fund) -> None:
    fund({"h1": 10})
    with pytest.raises(NotFound):
        ledger.top_up("ghost", 5, transfer_id="t-9")
    with pytest.raises(NotFound):
        ledger.open_period("p1", {"h1": 5, "ghost": 5})
    with pytest.raises(NotFound):
        ledger.record_assessments("nope", 1, 0.0, [row("h1", 1.0)])
    with pytest.raises(NotFound):
        ledger.close_period("nope")
    with pytest.raises(NotFound):
        ledger.get_transfer("nope")
    with pytest.raises(NotFound):
        ledger.controller_state()
    assert available(ledger, "h1") == 10  # the failed open committed nothing


def test_two_phase_transfers_resolve_once(ledger: Ledger, fund) -> None:
    fund({"h1": 50, "h2": 0})
    ledger.create_pending("r-1", "wallet:h1", "wallet:h2", 40)
    assert available(ledger, "h1") == 10
    posted = ledger.post_pending("r-2", "r-1", 15)
    assert posted.amount_tokens == 15 and posted.pending_id == "r-1"
    assert ledger.post_pending("r-2", "r-1", 15) == posted
    with pytest.raises(AlreadyResolved):
        ledger.void_pending("r-3", "r-1")
    with pytest.raises(IdempotencyConflict):
        ledger.post_pending("r-2", "r-1", 16)
    assert available(ledger, "h1") == 35
    assert available(ledger, "h2") == 15
    ledger.create_pending("r-4", "wallet:h1", "wallet:h2", 5)
    with pytest.raises(InvalidInput):
        ledger.post_pending("r-5", "r-4", 6)
    ledger.void_pending("r-6", "r-4")
    assert available(ledger, "h1") == 35
    assert ledger.verify().clean


def test_cavs_commit_nothing_and_humans_commit_their_toll(ledger: Ledger, fund) -> None:
    fund({"h1": 100, "h2": 100}, cavs=("c1",))
    period = ledger.open_period("p1", {"h1": 20, "h2": 30, "c1": 25})
    tolls = {toll.vehicle_id: toll for toll in period.tolls}
    assert tolls["c1"].toll_tokens == 0 and tolls["c1"].pending_transfer_id is None
    assert tolls["h1"].pending_transfer_id == "p1:commit:h1"
    assert available(ledger, "h1") == 80 and available(ledger, "h2") == 70
    assert ledger.get_account(ESCROW).credits_pending_tokens == 50
    assert ledger.open_period("p1", {"h1": 20, "h2": 30, "c1": 25}) == period
    with pytest.raises(IdempotencyConflict):
        ledger.open_period("p1", {"h1": 21, "h2": 30, "c1": 25})


def test_full_compliance_gets_the_whole_toll_back(ledger: Ledger, fund) -> None:
    fund({"h1": 100, "h2": 100})
    ledger.open_period("p1", {"h1": 40, "h2": 40})
    for k in range(1, 6):
        result = ledger.record_assessments("p1", k, 0.1, [row("h1", 1.0), row("h2", 0.5)])
        assert result.charges_tokens["h1"] == 0
        assert result.charges_tokens["h2"] == 2  # floor(40 * 0.1 * 0.5)
    settlement = ledger.close_period("p1")
    assert settlement.refunded_tokens == {"h1": 40, "h2": 30}
    assert settlement.charged_tokens == {"h1": 0, "h2": 10}
    assert available(ledger, "h1") == 100 and available(ledger, "h2") == 90
    assert ledger.get_account(POOL).posted_balance_tokens == 10
    escrow = ledger.get_account(ESCROW)
    assert escrow.credits_pending_tokens == 0 and escrow.posted_balance_tokens == 0
    assert ledger.close_period("p1") == settlement
    assert ledger.verify().clean


def test_charges_never_exceed_the_toll(ledger: Ledger, fund) -> None:
    fund({"h1": 100})
    ledger.open_period("p1", {"h1": 25})
    charges = [
        ledger.record_assessments("p1", k, 1.0, [row("h1", 0.0)]).charges_tokens["h1"]
        for k in range(1, 20)
    ]
    assert sum(charges) == 25 and charges[0] == 2 and charges[-1] == 0
    assert ledger.close_period("p1").charged_tokens == {"h1": 25}
    assert available(ledger, "h1") == 75
    assert ledger.verify().clean


def test_larger_deviation_costs_more(ledger: Ledger, fund) -> None:
    fund({"h1": 1000, "h2": 1000, "h3": 1000})
    ledger.open_period("p1", {"h1": 100, "h2": 100, "h3": 100})
    tick = ledger.record_assessments("p1", 1, 0.0, [row("h1", 0.9), row("h2", 0.5), row("h3", 0.0)])
    assert tick.charges_tokens == {"h1": 1, "h2": 5, "h3": 10}


def test_charge_rule_is_frozen_per_period(engine, clock, fund) -> None:
    steep = Ledger(engine, clock=clock, charge_rule=ChargeRule(0.5, 2.0, 1.0))
    steep.setup()
    for vehicle_id in ("h1", "h2"):
        steep.create_wallet(vehicle_id)
        steep.top_up(vehicle_id, 100, transfer_id=f"fund-{vehicle_id}")
    steep.open_period("p1", {"h1": 100})
    mild = Ledger(engine, clock=clock)
    mild.open_period("p2", {"h2": 100})
    # p1: floor(100 * 0.5 * 0.5**2 * (1 + 1 * 0.4)) = 17; p2: floor(100 * 0.1 * 0.5) = 5
    assert mild.record_assessments("p1", 1, 0.0, [row("h1", 0.5, 0.4)]).total_tokens == 17
    assert steep.record_assessments("p2", 1, 0.0, [row("h2", 0.5, 0.4)]).total_tokens == 5


def test_assessment_replay_conflict_and_order(ledger: Ledger, fund) -> None:
    fund({"h1": 100}, cavs=("c1",))
    ledger.open_period("p1", {"h1": 50, "c1": 0})
    rows = [row("h1", 0.2), row("c1", 1.0)]
    first = ledger.record_assessments("p1", 3, 0.25, rows)
    assert first.charges_tokens == {"h1": 4, "c1": 0}
    assert ledger.record_assessments("p1", 3, 0.25, list(reversed(rows))) == first
    with pytest.raises(IdempotencyConflict):
        ledger.record_assessments("p1", 3, 0.26, rows)
    with pytest.raises(OutOfOrder):
        ledger.record_assessments("p1", 2, 0.25, rows)
    with pytest.raises(NotFound):
        ledger.record_assessments("p1", 4, 0.25, [row("stranger", 1.0)])
    assert ledger.get_period("p1").tolls[1].charged_tokens == 4
    assert ledger.verify().clean


def test_a_tick_in_its_drivers_own_trips_is_one_write_and_skips_a_settled_trip(
    ledger: Ledger, fund
) -> None:
    """``record_ticks``: one maneuver's tick k in several periods (each driver's trip), as
    ``record_assessments`` records each; a trip closed meanwhile takes none (None), and
    the same call again is a replay."""
    fund({"h1": 100, "h2": 100, "h3": 100})
    for h in ("h1", "h2", "h3"):
        ledger.open_period(f"trip-{h}", {h: 40})
    ledger.close_period("trip-h3")  # h3 left the road
    groups = {"trip-h1": [row("h1", 0.2)], "trip-h2": [row("h2", 0.9)], "trip-h3": [row("h3", 0.1)]}
    done = ledger.record_ticks(0, 0.25, groups, maneuver_id="m-1")
    assert done["trip-h3"] is None and done["trip-h1"] is not None and done["trip-h2"] is not None
    assert ledger.record_ticks(0, 0.25, groups, maneuver_id="m-1") == done  # a replay
    alone = ledger.record_assessments("trip-h1", 0, 0.25, [row("h1", 0.2)], maneuver_id="m-1")
    assert alone == done["trip-h1"]
    charged = {
        h: ledger.get_period(f"trip-{h}").tolls[0].charged_tokens for h in ("h1", "h2", "h3")
    }
    assert charged["h1"] > charged["h2"] >= 0 and charged["h3"] == 0
    assert [a.k for a in ledger.period_assessments("trip-h3").items] == []
    with pytest.raises(InvalidInput):
        ledger.record_ticks(0, 0.25, {"trip-h1": []}, maneuver_id="m-1")
    assert ledger.verify().clean


def test_a_period_is_a_trip_over_many_maneuvers(ledger: Ledger, fund) -> None:
    """Each maneuver numbers its ticks from 0 in the period; replays, conflicts and order
    are per maneuver; the charges of all add up within the toll, and the controller's
    state is each driver's latest row, whatever maneuver it was in."""
    fund({"h1": 100, "h2": 100})
    ledger.open_period("trip", {"h1": 50, "h2": 50})
    first = ledger.record_assessments("trip", 0, 0.2, [row("h1", 0.2)], maneuver_id="m-1")
    ledger.record_assessments("trip", 2, 0.3, [row("h1", 0.2, 0.1)], maneuver_id="m-1")
    other = ledger.record_assessments(
        "trip", 0, 0.1, [row("h1", 0.5), row("h2", 1.0)], maneuver_id="m-2"
    )
    assert (first.maneuver_id, other.maneuver_id) == ("m-1", "m-2")
    assert ledger.record_assessments("trip", 0, 0.2, [row("h1", 0.2)], maneuver_id="m-1") == first
    with pytest.raises(IdempotencyConflict, match="of maneuver m-2") as conflict:
        ledger.record_assessments(
            "trip", 0, 0.2, [row("h1", 0.5), row("h2", 1.0)], maneuver_id="m-2"
        )
    assert conflict.value.field == "global_cost"
    with pytest.raises(OutOfOrder, match="of maneuver m-1"):
        ledger.record_assessments("trip", 1, 0.2, [row("h1", 0.1)], maneuver_id="m-1")
    ledger.record_assessments("trip", 0, 0.3, [row("h1", 0.2)], maneuver_id="m-3")
    with pytest.raises(InvalidInput):
        ledger.record_assessments("trip", 1, 0.2, [row("h1", 0.1)], maneuver_id="bad id")
    state = ledger.controller_state("trip")
    assert (state.maneuver_id, state.k, state.global_cost) == ("m-3", 0, 0.3)
    assert state.last_k_by_vehicle == {"h1": 0, "h2": 0}
    history = ledger.controller_history("trip", limit=2)  # one k alone fills the page
    assert [(t.k, t.maneuver_id) for t in history.items] == [(0, "m-1"), (0, "m-2"), (0, "m-3")]
    rest = ledger.controller_history("trip", after_k=history.next_after or 0, limit=2)
    assert [(t.k, t.maneuver_id, t.global_cost) for t in rest.items] == [(2, "m-1", 0.3)]
    assert rest.next_after is None
    only = ledger.controller_history("trip", maneuver_id="m-2").items
    assert [(t.k, t.global_cost) for t in only] == [(0, 0.1)]
    charged = {t.vehicle_id: t.charged_tokens for t in ledger.get_period("trip").tolls}
    rows = ledger.period_assessments("trip").items
    assert {(r.maneuver_id, r.k, r.vehicle_id) for r in rows} == {
        ("m-1", 0, "h1"),
        ("m-1", 2, "h1"),
        ("m-2", 0, "h1"),
        ("m-2", 0, "h2"),
        ("m-3", 0, "h1"),
    }
    assert charged["h1"] == sum(r.charge_tokens for r in rows if r.vehicle_id == "h1") > 0
    settled = ledger.close_period("trip")
    assert settled.refunded_tokens["h1"] == 50 - charged["h1"]
    assert settled.refunded_tokens["h2"] == 50 - charged["h2"]
    assert ledger.verify().clean


def test_closed_and_expired_periods_take_no_writes(ledger: Ledger, fund, clock) -> None:
    fund({"h1": 100})
    ledger.open_period("p1", {"h1": 10})
    ledger.close_period("p1")
    with pytest.raises(PeriodClosed):
        ledger.record_assessments("p1", 1, 0.0, [row("h1", 1.0)])
    with pytest.raises(PeriodClosed):
        ledger.expire_period("p1")
    ledger.open_period("p2", {"h1": 10})
    ledger.expire_period("p2")
    with pytest.raises(PeriodClosed):
        ledger.close_period("p2")
    with pytest.raises(InvalidInput):  # period tolls are settled by their period only
        ledger.void_pending("v-1", "p2:commit:h1")
    assert ledger.verify().clean


def test_unsettled_periods_expire_to_a_full_refund(ledger: Ledger, fund, clock) -> None:
    fund({"h1": 100, "h2": 100})
    ledger.open_period("short", {"h1": 30}, timeout_s=60)
    ledger.open_period("long", {"h2": 30}, timeout_s=600)
    ledger.record_assessments("short", 1, 1.0, [row("h1", 0.0)])
    assert ledger.expire_due().period_ids == []
    clock.now += 61
    assert ledger.expire_due().period_ids == ["short"]
    assert ledger.expire_due().period_ids == []
    assert available(ledger, "h1") == 100
    assert ledger.settlement("short").refunded_tokens == {"h1": 30}
    assert ledger.get_period("long").status == "open"
    assert ledger.get_transfer("short:expire:h1").kind == "expire"
    assert ledger.verify().clean


def test_redistribution_shares_the_charges_by_what_drivers_kept(engine, clock) -> None:
    ledger = Ledger(engine, clock=clock, redistribute=True)
    ledger.setup()
    for vehicle_id in ("h1", "h2", "h3"):
        ledger.create_wallet(vehicle_id)
        ledger.top_up(vehicle_id, 100, transfer_id=f"fund-{vehicle_id}")
    ledger.open_period("p1", {"h1": 50, "h2": 50, "h3": 50})
    ledger.record_assessments("p1", 1, 0.5, [row("h1", 1.0), row("h2", 1.0), row("h3", 0.0)])
    settlement = ledger.close_period("p1")
    assert settlement.charged_tokens == {"h1": 0, "h2": 0, "h3": 5}
    # h1 and h2 kept 50 each, h3 kept 45: shares floor(5 * 50 / 145) = 1 each, h3 gets 1
    assert settlement.redistributed_tokens == {"h1": 1, "h2": 1, "h3": 1}
    assert ledger.get_account(POOL).posted_balance_tokens == 2
    total = sum(available(ledger, v) for v in ("h1", "h2", "h3"))
    assert total + 2 == 300
    assert ledger.verify().clean


def test_controller_state_survives_a_restart(database_url, engine, clock, fund) -> None:
    ledger = Ledger(engine, clock=clock)
    ledger.setup()
    fund({"h1": 100, "h2": 100})
    ledger.open_period("p1", {"h1": 10, "h2": 10})
    ledger.record_assessments("p1", 1, 0.1, [row("h1", 0.9, 0.01), row("h2", 0.8, 0.02)])
    ledger.record_assessments("p1", 2, 0.15, [row("h1", 0.7, 0.03)])
    restarted = Ledger(engine, clock=clock)
    state = restarted.controller_state()
    assert state.period_id == "p1" and state.k == 2 and state.global_cost == 0.15
    assert state.individual_cost == {"h1": 0.03, "h2": 0.02}
    assert state.last_k_by_vehicle == {"h1": 2, "h2": 1}
    assert state.compliance_avg == {"h1": 0.7, "h2": 0.8}
    assert restarted.controller_state("p1") == state
    history = restarted.controller_history("p1")
    assert [(tick.k, tick.global_cost) for tick in history.items] == [(1, 0.1), (2, 0.15)]
    restarted.record_assessments("p1", 3, 0.2, [row("h1", 1.0, 0.0)])
    assert ledger.controller_state().k == 3


def test_audit_queries_page_in_journal_order(ledger: Ledger, fund) -> None:
    fund({"h1": 0})
    for i in range(7):
        ledger.top_up("h1", 10 + i, transfer_id=f"t-{i}")
    seen, after = [], 0
    while True:
        page = ledger.wallet_entries("h1", after_seq=after, limit=3)
        seen.extend(page.items)
        if page.next_after is None:
            break
        after = page.next_after
    assert [t.id for t in seen] == [f"t-{i}" for i in range(7)]
    assert [t.seq for t in seen] == sorted(t.seq for t in seen)
    ledger.open_period("p1", {"h1": 20})
    ledger.record_assessments("p1", 1, 0.0, [row("h1", 0.5)])
    ledger.record_assessments("p1", 2, 0.0, [row("h1", 0.5)])
    ledger.close_period("p1")
    assessments = ledger.period_assessments("p1", limit=1)
    assert [a.k for a in assessments.items] == [1] and assessments.next_after is not None
    second = ledger.period_assessments("p1", after_seq=assessments.next_after)
    assert [a.k for a in second.items] == [2]
    kinds = [t.kind for t in ledger.period_transfers("p1").items]
    assert kinds == ["pending", "post", "single"]


def test_verify_finds_an_altered_amount(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100, "h2": 0})
    ledger.transfer("x-1", "wallet:h1", "wallet:h2", 10)
    ledger.transfer("x-2", "wallet:h1", "wallet:h2", 10)
    assert ledger.verify().clean
    with engine.begin() as conn:
        conn.execute(update(Transfer).where(Transfer.id == "x-1").values(amount_tokens=11))
    report = ledger.verify()
    assert not report.clean
    assert "hash does not recompute" in report.first_mismatch
    assert any("journal gives" in m for m in report.mismatches)


def test_verify_finds_a_balance_changed_behind_its_back(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100, "h2": 0})
    with engine.begin() as conn:
        conn.execute(
            update(Account).where(Account.code == "wallet:h2").values(credits_posted_tokens=5)
        )
    report = ledger.verify()
    assert not report.clean
    assert report.first_mismatch.startswith("account wallet:h2: credits_posted_tokens is 5")


def test_verify_finds_a_deleted_row(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100, "h2": 0})
    ledger.transfer("x-1", "wallet:h1", "wallet:h2", 10)
    ledger.transfer("x-2", "wallet:h1", "wallet:h2", 10)
    assert ledger.seal() is not None
    with engine.begin() as conn:
        conn.execute(text("DELETE FROM ledger_transfers WHERE id = 'x-1'"))
    report = ledger.verify()
    assert not report.clean
    assert report.first_mismatch.startswith("block 1: row_count is 3, its rows give 2")


def test_verify_finds_a_deleted_unsealed_row_by_the_balances(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100, "h2": 0})
    ledger.seal()
    ledger.transfer("x-1", "wallet:h1", "wallet:h2", 10)
    ledger.transfer("x-2", "wallet:h1", "wallet:h2", 10)
    with engine.begin() as conn:
        conn.execute(text("DELETE FROM ledger_transfers WHERE id = 'x-1'"))
    report = ledger.verify()
    assert not report.clean and report.unsealed_rows == 1
    assert report.first_mismatch.startswith("transfer x-2: balances after are")


def test_verify_finds_an_assessment_of_no_toll(ledger: Ledger, engine, fund) -> None:
    """A row moved to a period that holds no toll of its driver, its hash recomputed:
    no key refuses it (0012), verify() does."""
    fund({"h1": 100, "h2": 100})
    ledger.open_period("p1", {"h1": 10})
    ledger.open_period("p2", {"h2": 10})
    ledger.record_assessments("p1", 1, 0.0, [row("h1", 1.0)])
    with engine.begin() as conn:
        stored = dict(conn.execute(select(ASSESSMENT)).mappings().one())
        stored["period_id"] = "p2"
        conn.execute(
            update(ASSESSMENT)
            .where(ASSESSMENT.c.seq == stored["seq"])
            .values(period_id="p2", hash=assessment_hash(stored))
        )
    report = ledger.verify()
    assert report.mismatches == ["assessment of h1 in p2: no such toll"]


def test_negative_zero_floats_keep_the_chain_verifiable(ledger: Ledger, fund) -> None:
    fund({"h1": 100})
    ledger.open_period("p1", {"h1": 10})
    ledger.record_assessments("p1", 1, -0.0, [AssessmentRow("h1", -0.0, 1.0, 1.0, 1.0, -0.0)])
    assert ledger.verify().clean
    assert ledger.controller_state().global_cost == 0.0


def test_an_unreachable_database_raises_unavailable(tmp_path) -> None:
    ledger = Ledger(make_engine(f"sqlite:///{tmp_path / 'missing-folder' / 'x.sqlite3'}"))
    with pytest.raises(Unavailable):
        ledger.top_up("h1", 5, transfer_id="t-1")
    with pytest.raises(Unavailable):
        ledger.get_wallet("h1")
    ledger.engine.dispose()


def test_in_memory_sqlite_and_other_backends_are_refused() -> None:
    with pytest.raises(InvalidInput):
        make_engine("sqlite://")
    with pytest.raises(InvalidInput):
        make_engine("mysql://u@localhost/db")
