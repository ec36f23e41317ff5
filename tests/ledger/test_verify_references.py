"""No foreign key guards the journal's references (migrations 0012 and 0014): verify()
does. Each test breaks one reference with SQL, as someone with database access could,
and expects verify() to name it."""

from __future__ import annotations

from sqlalchemy import text

from ledger.service import Ledger


def _mismatches(ledger: Ledger) -> list[str]:
    report = ledger.verify()
    assert not report.clean
    return report.mismatches


def test_a_clean_ledger_with_every_kind_of_reference_verifies(ledger: Ledger, fund) -> None:
    fund({"h1": 100, "h2": 100})
    ledger.open_period("p1", {"h1": 10, "h2": 20})
    ledger.create_pending("q-1", "wallet:h1", "pool", 5, timeout_s=60.0)
    ledger.close_period("p1")
    assert ledger.verify().clean


def test_a_transfer_naming_a_deleted_account_is_found(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100})
    ledger.create_wallet("h2")
    ledger.transfer("x-1", "wallet:h1", "wallet:h2", 10)
    with engine.begin() as conn:
        account_id = conn.execute(
            text("SELECT id FROM ledger_accounts WHERE code = 'wallet:h2'")
        ).scalar_one()
        conn.execute(text("DELETE FROM ledger_accounts WHERE code = 'wallet:h2'"))
    assert f"transfers name unknown account id {account_id}" in _mismatches(ledger)


def test_a_deadline_of_no_transfer_is_found(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100})
    ledger.create_pending("q-1", "wallet:h1", "pool", 5, timeout_s=60.0)
    with engine.begin() as conn:
        conn.execute(text("UPDATE ledger_pending_timeouts SET pending_id = 'nobody'"))
    assert _mismatches(ledger) == [
        "deadline table: nobody is there but resolved or unknown",
        "deadline table: q-1 is missing",
    ]


def test_a_toll_of_a_deleted_period_is_found(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100})
    ledger.open_period("p1", {"h1": 10})
    with engine.begin() as conn:
        conn.execute(text("DELETE FROM ledger_periods WHERE id = 'p1'"))
    assert "toll p1/h1: no such period" in _mismatches(ledger)


def test_a_toll_moved_to_another_wallet_is_found(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100, "h2": 100})
    ledger.open_period("p1", {"h1": 10})
    with engine.begin() as conn:
        other = conn.execute(
            text("SELECT id FROM ledger_accounts WHERE code = 'wallet:h2'")
        ).scalar_one()
        conn.execute(text("UPDATE ledger_period_tolls SET account_id = :a"), {"a": other})
    found = _mismatches(ledger)
    assert found[0] == f"toll p1/h1: account {other} is not wallet:h1"
    assert "toll p1/h1: p1:commit:h1 is not the pending commit of its toll" in found


def test_a_toll_whose_commit_is_not_its_own_is_found(ledger: Ledger, engine, fund) -> None:
    fund({"h1": 100})
    ledger.open_period("p1", {"h1": 10})
    ledger.transfer("x-1", "wallet:h1", "pool", 10)
    for commit in ("nothing", "x-1"):
        with engine.begin() as conn:
            conn.execute(
                text("UPDATE ledger_period_tolls SET pending_transfer_id = :c"), {"c": commit}
            )
        expected = f"toll p1/h1: {commit} is not the pending commit of its toll"
        assert _mismatches(ledger) == [expected]
