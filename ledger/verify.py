"""``verify``: recompute the journal and compare it with the stored state.

Checks, in order, and reports the first mismatch (and up to 20 in all):

1. the hash chain: sequence numbers 1..N without gap over transfers and
   assessments together, each row's ``prev_hash`` is the previous row's hash,
   each hash recomputes, and the head row holds the last one;
2. every resolving transfer (post, void, expire) refers to a pending transfer
   with the same accounts and a fitting amount;
3. every account's four counters equal the sums recomputed from the transfers,
   no account but issuance is overdrawn, and over all accounts
   sum(debits) = sum(credits), pending and posted;
4. every period: the charges stored per toll equal the sum of its assessment
   charges and stay within the toll; a closed period posted exactly the
   charges and voided the rest, an expired one released every toll, an open
   one left its tolls pending.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from sqlalchemy import Connection, select

from ledger.journal import GENESIS_HASH, assessment_hash, transfer_hash
from ledger.models import AccountKind, ChainHead, Period, PeriodStatus, TransferKind
from ledger.queries import ACCOUNT, ASSESSMENT, TOLL, TRANSFER
from ledger.schemas import VerifyReport

MAX_REPORTED = 20
_COUNTERS = (
    "debits_pending_tokens",
    "debits_posted_tokens",
    "credits_pending_tokens",
    "credits_posted_tokens",
)


class _Findings:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, message: str) -> None:
        if len(self.items) < MAX_REPORTED:
            self.items.append(message)


def verify_ledger(conn: Connection) -> VerifyReport:
    findings = _Findings()
    transfers = [
        dict(r) for r in conn.execute(select(TRANSFER).order_by(TRANSFER.c.seq)).mappings()
    ]
    assessments = [
        dict(r) for r in conn.execute(select(ASSESSMENT).order_by(ASSESSMENT.c.seq)).mappings()
    ]
    head = conn.execute(select(ChainHead.seq, ChainHead.hash).where(ChainHead.id == 1)).first()
    head_hash = GENESIS_HASH if head is None else head.hash
    if head is None:
        findings.add("the chain head row is missing")
    else:
        _check_chain(transfers, assessments, head.seq, head.hash, findings)
    by_id = {t["id"]: t for t in transfers}
    _check_references(transfers, by_id, findings)
    _check_balances(conn, transfers, by_id, findings)
    _check_periods(conn, transfers, assessments, findings)
    return VerifyReport(
        clean=not findings.items,
        journal_rows=len(transfers) + len(assessments),
        transfers=len(transfers),
        assessments=len(assessments),
        head_hash=head_hash,
        first_mismatch=findings.items[0] if findings.items else None,
        mismatches=findings.items,
    )


def _check_chain(
    transfers: list[dict[str, Any]],
    assessments: list[dict[str, Any]],
    head_seq: int,
    head_hash: str,
    findings: _Findings,
) -> None:
    rows = sorted(
        [("T", row) for row in transfers] + [("A", row) for row in assessments],
        key=lambda item: item[1]["seq"],
    )
    prev_hash = GENESIS_HASH
    for expected_seq, (tag, row) in enumerate(rows, start=1):
        name = f"{'transfer' if tag == 'T' else 'assessment'} seq {row['seq']}"
        if row["seq"] != expected_seq:
            findings.add(f"journal gap: expected seq {expected_seq}, found {name}")
            return
        if row["prev_hash"] != prev_hash:
            findings.add(f"{name}: prev_hash does not match the previous row's hash")
            return
        recomputed = (
            transfer_hash(prev_hash, row) if tag == "T" else assessment_hash(prev_hash, row)
        )
        if recomputed != row["hash"]:
            findings.add(f"{name}: hash does not recompute (row altered)")
            return
        prev_hash = row["hash"]
    if head_seq != len(rows) or head_hash != prev_hash:
        findings.add(f"chain head (seq {head_seq}) does not match the last row (seq {len(rows)})")


def _check_references(
    transfers: list[dict[str, Any]], by_id: dict[str, dict[str, Any]], findings: _Findings
) -> None:
    for row in transfers:
        if row["kind"] not in TransferKind.RESOLVING:
            continue
        pending = by_id.get(row["pending_id"])
        if pending is None or pending["kind"] != TransferKind.PENDING:
            findings.add(f"transfer {row['id']} resolves {row['pending_id']}, not a pending")
            continue
        same_accounts = (row["debit_account_id"], row["credit_account_id"]) == (
            pending["debit_account_id"],
            pending["credit_account_id"],
        )
        if not same_accounts or pending["seq"] > row["seq"]:
            findings.add(f"transfer {row['id']} does not match its pending {pending['id']}")
        too_much = row["amount_tokens"] > pending["amount_tokens"]
        partial = row["amount_tokens"] != pending["amount_tokens"]
        if too_much or (row["kind"] != TransferKind.POST and partial):
            findings.add(f"transfer {row['id']} moves {row['amount_tokens']} of a "
                         f"{pending['amount_tokens']}-token pending")  # fmt: skip


def _recompute_balances(
    transfers: list[dict[str, Any]], by_id: dict[str, dict[str, Any]]
) -> dict[int, dict[str, int]]:
    balances: dict[int, dict[str, int]] = defaultdict(lambda: dict.fromkeys(_COUNTERS, 0))
    for row in transfers:
        debit, credit = balances[row["debit_account_id"]], balances[row["credit_account_id"]]
        amount = row["amount_tokens"]
        if row["kind"] == TransferKind.SINGLE:
            debit["debits_posted_tokens"] += amount
            credit["credits_posted_tokens"] += amount
        elif row["kind"] == TransferKind.PENDING:
            debit["debits_pending_tokens"] += amount
            credit["credits_pending_tokens"] += amount
        else:
            pending = by_id.get(row["pending_id"])
            released = pending["amount_tokens"] if pending else amount
            debit["debits_pending_tokens"] -= released
            credit["credits_pending_tokens"] -= released
            if row["kind"] == TransferKind.POST:
                debit["debits_posted_tokens"] += amount
                credit["credits_posted_tokens"] += amount
    return balances


def _check_balances(
    conn: Connection,
    transfers: list[dict[str, Any]],
    by_id: dict[str, dict[str, Any]],
    findings: _Findings,
) -> None:
    recomputed = _recompute_balances(transfers, by_id)
    accounts = conn.execute(select(ACCOUNT).order_by(ACCOUNT.c.id)).mappings().all()
    known = {account["id"] for account in accounts}
    for account_id in sorted(set(recomputed) - known):
        findings.add(f"transfers name unknown account id {account_id}")
    totals = dict.fromkeys(_COUNTERS, 0)
    for account in accounts:
        expected = recomputed.get(account["id"], dict.fromkeys(_COUNTERS, 0))
        for name in _COUNTERS:
            totals[name] += account[name]
            if account[name] != expected[name]:
                findings.add(f"account {account['code']}: {name} is {account[name]}, "
                             f"the journal gives {expected[name]}")  # fmt: skip
        spent = account["debits_pending_tokens"] + account["debits_posted_tokens"]
        if account["kind"] != AccountKind.ISSUANCE and spent > account["credits_posted_tokens"]:
            findings.add(f"account {account['code']} is overdrawn")
    for kind in ("pending", "posted"):
        debits, credits = totals[f"debits_{kind}_tokens"], totals[f"credits_{kind}_tokens"]
        if debits != credits:
            findings.add(f"sum of {kind} debits {debits} != sum of {kind} credits {credits}")


def _check_periods(
    conn: Connection,
    transfers: list[dict[str, Any]],
    assessments: list[dict[str, Any]],
    findings: _Findings,
) -> None:
    charges: dict[tuple[str, str], int] = defaultdict(int)
    for row in assessments:
        charges[(row["period_id"], row["vehicle_id"])] += row["charge_tokens"]
    resolutions = {t["pending_id"]: t for t in transfers if t["pending_id"] is not None}
    pool_moves = {t["id"]: t["amount_tokens"] for t in transfers if t["id"].endswith(":pool")}
    statuses = {row.id: row.status for row in conn.execute(select(Period.id, Period.status))}
    collected: dict[str, int] = defaultdict(int)
    for toll in conn.execute(select(TOLL).order_by(TOLL.c.period_id, TOLL.c.vehicle_id)):
        name = f"toll {toll.period_id}/{toll.vehicle_id}"
        if toll.charged_tokens != charges[(toll.period_id, toll.vehicle_id)]:
            findings.add(f"{name}: charged {toll.charged_tokens}, assessments sum to "
                         f"{charges[(toll.period_id, toll.vehicle_id)]}")  # fmt: skip
        if not 0 <= toll.charged_tokens <= toll.toll_tokens:
            findings.add(f"{name}: charged {toll.charged_tokens} outside [0, toll]")
        if toll.pending_transfer_id is None:
            continue
        status = statuses.get(toll.period_id)
        resolution = resolutions.get(toll.pending_transfer_id)
        expected = _expected_resolution(status, toll.charged_tokens)
        actual = None if resolution is None else (resolution["kind"], resolution["amount_tokens"])
        if expected is not None and expected[1] == -1 and actual is not None:
            expected = (expected[0], toll.toll_tokens)
        if actual != expected:
            findings.add(f"{name}: period {status} expects {expected}, found {actual}")
        if status == PeriodStatus.CLOSED:
            collected[toll.period_id] += toll.charged_tokens
    for period_id, tokens in sorted(collected.items()):
        if pool_moves.get(f"{period_id}:pool", 0) != tokens:
            findings.add(f"period {period_id}: {tokens} tokens charged, "
                         f"{pool_moves.get(f'{period_id}:pool', 0)} moved to the pool")  # fmt: skip


def _expected_resolution(status: str | None, charged_tokens: int) -> tuple[str, int] | None:
    """The (kind, amount) that must resolve a toll; amount -1 means the whole toll."""
    if status == PeriodStatus.CLOSED:
        if charged_tokens > 0:
            return (TransferKind.POST, charged_tokens)
        return (TransferKind.VOID, -1)
    if status == PeriodStatus.EXPIRED:
        return (TransferKind.EXPIRE, -1)
    return None
