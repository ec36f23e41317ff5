"""``verify``: recompute the journal and compare it with the stored state.

Checks, in order, and reports the first mismatch (and up to 20 in all):

1. the journal: every row's hash recomputes and no sequence number is used twice;
   the blocks chain from genesis (numbers 1..B, each ``prev_hash`` the previous
   block's hash, each hash recomputes, the transaction ranges follow each other),
   each block's row count, first and last seq and digest recompute from the rows of
   its transactions, and the head row names the last block;
2. every resolving transfer (post, void, expire) refers to a pending transfer with
   the same accounts and a fitting amount, a post or void comes before the pending
   transfer's deadline and an expire not before it, and the deadline table holds
   exactly the unresolved pending transfers that have one;
3. every account's four counters equal the sums recomputed from the transfers in
   journal order, each transfer's balances-after equal the recomputed running
   balances, no account but issuance is overdrawn, and over all accounts
   sum(debits) = sum(credits), pending and posted;
4. every period: each toll's period, wallet and pending commit exist and agree
   (the references no foreign key checks since migration 0014), the period's deadline
   is the one each commit carries in the journal, every assessment
   belongs to a toll of its period, the charges
   stored per toll equal the sum of its assessment charges and stay within the
   toll, no assessment is dated at or past the deadline, a closed period posted
   exactly the charges and voided the rest before its deadline, an expired one
   released every toll, an open one left its tolls pending.

What it proves: rows in sealed blocks cannot have been changed, removed, added or
reordered unless every later block hash was recomputed too; with signed checkpoints
(``ledger.checkpoints``) not even then. Rows after the last seal (``unsealed_rows``)
are only checked for their own hash and against the balances.
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

from sqlalchemy import Connection, select

from ledger.journal import (
    GENESIS_HASH,
    assessment_hash,
    block_hash,
    rows_digest,
    transfer_hash,
)
from ledger.models import (
    AccountKind,
    Block,
    ChainHead,
    PendingTimeout,
    Period,
    PeriodStatus,
    TransferKind,
)
from ledger.queries import ACCOUNT, ASSESSMENT, TOLL, TRANSFER
from ledger.schemas import VerifyReport

MAX_REPORTED = 20
_COUNTERS = (
    "debits_pending_tokens",
    "debits_posted_tokens",
    "credits_pending_tokens",
    "credits_posted_tokens",
)


class Findings:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, message: str) -> None:
        if len(self.items) < MAX_REPORTED:
            self.items.append(message)


def verify_ledger(conn: Connection) -> VerifyReport:
    findings = Findings()
    transfers = [
        dict(r) for r in conn.execute(select(TRANSFER).order_by(TRANSFER.c.seq)).mappings()
    ]
    assessments = [
        dict(r) for r in conn.execute(select(ASSESSMENT).order_by(ASSESSMENT.c.seq)).mappings()
    ]
    blocks = [
        dict(r) for r in conn.execute(select(Block.__table__).order_by(Block.number)).mappings()
    ]
    head = conn.execute(select(ChainHead.__table__).where(ChainHead.id == 1)).mappings().first()
    _check_rows(transfers, assessments, findings)
    sealed = _check_blocks(transfers, assessments, blocks, head, findings)
    by_id = {t["id"]: t for t in transfers}
    _check_references(transfers, by_id, findings)
    _check_timeouts(conn, transfers, findings)
    accounts = conn.execute(select(ACCOUNT).order_by(ACCOUNT.c.id)).mappings().all()
    _check_balances(accounts, transfers, by_id, findings)
    codes = {account["id"]: account["code"] for account in accounts}
    _check_periods(conn, transfers, by_id, codes, assessments, findings)
    rows = len(transfers) + len(assessments)
    return VerifyReport(
        clean=not findings.items,
        journal_rows=rows,
        transfers=len(transfers),
        assessments=len(assessments),
        head_hash=blocks[-1]["hash"] if blocks else GENESIS_HASH,
        first_mismatch=findings.items[0] if findings.items else None,
        mismatches=findings.items,
        blocks=len(blocks),
        sealed_rows=sealed,
        unsealed_rows=rows - sealed,
    )


def _check_rows(
    transfers: list[dict[str, Any]], assessments: list[dict[str, Any]], findings: Findings
) -> None:
    seen: set[int] = set()
    for tag, rows in (("transfer", transfers), ("assessment", assessments)):
        for row in rows:
            name = f"{tag} seq {row['seq']}"
            if row["seq"] in seen:
                findings.add(f"{name}: the sequence number is used twice")
            seen.add(row["seq"])
            recomputed = transfer_hash(row) if tag == "transfer" else assessment_hash(row)
            if recomputed != row["hash"]:
                findings.add(f"{name}: hash does not recompute (row altered)")


def _pending(block: dict[str, Any]) -> set[int]:
    return {int(x) for x in block["pending_txs"].split(",") if x}


def _block_index(tx_id: int, tx_tos: list[int], pendings: list[set[int]]) -> int | None:
    """The block that seals transaction ``tx_id``: the first one whose bound is above it
    and that does not list it as still running (None: not sealed yet)."""
    index = bisect.bisect_right(tx_tos, tx_id)
    while index < len(tx_tos) and tx_id in pendings[index]:
        index += 1
    return index if index < len(tx_tos) else None


def _check_blocks(
    transfers: list[dict[str, Any]],
    assessments: list[dict[str, Any]],
    blocks: list[dict[str, Any]],
    head: Any,
    findings: Findings,
) -> int:
    """Check the block chain and each block's rows; return how many rows are sealed."""
    tx_tos = [block["tx_to"] for block in blocks]
    pendings = [_pending(block) for block in blocks]
    members: list[list[tuple[int, str]]] = [[] for _ in blocks]
    for row in [*transfers, *assessments]:
        index = _block_index(row["tx_id"], tx_tos, pendings)
        if index is not None:
            members[index].append((row["seq"], row["hash"]))
    prev_hash, prev_tx_to, prev_pending = GENESIS_HASH, 0, set[int]()
    for number, (block, rows) in enumerate(zip(blocks, members, strict=True), start=1):
        name = f"block {block['number']}"
        rows.sort()
        expected = {
            "number": number,
            "row_count": len(rows),
            "first_seq": rows[0][0] if rows else None,
            "last_seq": rows[-1][0] if rows else None,
            "rows_digest": rows_digest(h for _, h in rows),
        }
        follows = block["tx_from"] == prev_tx_to <= block["tx_to"]
        again = {tx for tx in pendings[number - 1] if tx < prev_tx_to} - prev_pending
        if block["number"] != number or not follows or again:
            findings.add(f"{name}: the blocks do not follow each other (expected {number})")
        if block["prev_hash"] != prev_hash or block["hash"] != block_hash(prev_hash, block):
            findings.add(f"{name}: its hash does not chain (block altered or removed)")
        for field, value in expected.items():
            if block[field] != value:
                findings.add(
                    f"{name}: {field} is {block[field]}, its rows give {value} "
                    "(a sealed row was changed, removed or added)"
                )
        prev_hash, prev_tx_to = block["hash"], block["tx_to"]
        prev_pending = pendings[number - 1]
    last = (len(blocks), prev_hash, prev_tx_to, blocks[-1]["pending_txs"] if blocks else "")
    if head is None:
        findings.add("the chain head row is missing")
    elif (head["block"], head["hash"], head["tx_to"], head["pending_txs"]) != last:
        findings.add(
            f"chain head (block {head['block']}) does not match the last block ({len(blocks)})"
        )
    return sum(len(rows) for rows in members)


def _check_references(
    transfers: list[dict[str, Any]], by_id: dict[str, dict[str, Any]], findings: Findings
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
        expires = pending["expires_at_us"]
        # a toll's commit carries its period's deadline, but its period resolves it: an
        # expiry on the operator's word may come early (the period's checks cover it)
        timed = expires is not None and pending["period_id"] is None
        if timed and (row["kind"] == TransferKind.EXPIRE) != (row["created_at_us"] >= expires):
            findings.add(
                f"transfer {row['id']} resolves {pending['id']} on the wrong side of its deadline"
            )
        too_much = row["amount_tokens"] > pending["amount_tokens"]
        partial = row["amount_tokens"] != pending["amount_tokens"]
        if too_much or (row["kind"] != TransferKind.POST and partial):
            findings.add(
                f"transfer {row['id']} moves {row['amount_tokens']} of a "
                f"{pending['amount_tokens']}-token pending"
            )


def _check_timeouts(conn: Connection, transfers: list[dict[str, Any]], findings: Findings) -> None:
    resolved = {t["pending_id"] for t in transfers if t["pending_id"] is not None}
    expected = {  # a toll's commit carries its period's deadline, and its period expires it
        t["id"]: t["expires_at_us"]
        for t in transfers
        if t["expires_at_us"] is not None and t["id"] not in resolved and t["period_id"] is None
    }
    query = select(PendingTimeout.pending_id, PendingTimeout.expires_at_us)
    stored = {row[0]: row[1] for row in conn.execute(query)}
    for pending_id in sorted(set(expected) ^ set(stored)):
        state = "missing" if pending_id in expected else "there but resolved or unknown"
        findings.add(f"deadline table: {pending_id} is {state}")
    for pending_id in sorted(set(expected) & set(stored)):
        if expected[pending_id] != stored[pending_id]:
            findings.add(f"deadline table: {pending_id} has another deadline")


def _running(balance: dict[str, int]) -> tuple[int, int]:
    posted = balance["credits_posted_tokens"] - balance["debits_posted_tokens"]
    return posted, posted - balance["debits_pending_tokens"]


def _recompute_balances(
    transfers: list[dict[str, Any]], by_id: dict[str, dict[str, Any]], findings: Findings
) -> dict[int, dict[str, int]]:
    balances: dict[int, dict[str, int]] = defaultdict(lambda: dict.fromkeys(_COUNTERS, 0))
    for row in transfers:
        _apply_row(balances, row, by_id)
        stored = (
            row["debit_balance_after_tokens"],
            row["debit_available_after_tokens"],
            row["credit_balance_after_tokens"],
            row["credit_available_after_tokens"],
        )
        running = (
            *_running(balances[row["debit_account_id"]]),
            *_running(balances[row["credit_account_id"]]),
        )
        if stored != running:
            findings.add(
                f"transfer {row['id']}: balances after are {stored}, the journal gives {running}"
            )
    return balances


def _apply_row(
    balances: dict[int, dict[str, int]], row: dict[str, Any], by_id: dict[str, dict[str, Any]]
) -> None:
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


def _check_balances(
    accounts: Sequence[Any],
    transfers: list[dict[str, Any]],
    by_id: dict[str, dict[str, Any]],
    findings: Findings,
) -> None:
    recomputed = _recompute_balances(transfers, by_id, findings)
    known = {account["id"] for account in accounts}
    for account_id in sorted(set(recomputed) - known):
        findings.add(f"transfers name unknown account id {account_id}")
    totals = dict.fromkeys(_COUNTERS, 0)
    for account in accounts:
        expected = recomputed.get(account["id"], dict.fromkeys(_COUNTERS, 0))
        for name in _COUNTERS:
            totals[name] += account[name]
            if account[name] != expected[name]:
                findings.add(
                    f"account {account['code']}: {name} is {account[name]}, "
                    f"the journal gives {expected[name]}"
                )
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
    by_id: dict[str, dict[str, Any]],
    codes: dict[int, str],
    assessments: list[dict[str, Any]],
    findings: Findings,
) -> None:
    charges: dict[tuple[str, str], int] = defaultdict(int)
    for row in assessments:
        charges[(row["period_id"], row["vehicle_id"])] += row["charge_tokens"]
    resolutions = {t["pending_id"]: t for t in transfers if t["pending_id"] is not None}
    pool_moves = {t["id"]: t["amount_tokens"] for t in transfers if t["id"].endswith(":pool")}
    periods = {row.id: row for row in conn.execute(select(Period.__table__))}
    statuses = {period_id: row.status for period_id, row in periods.items()}
    _check_deadlines(periods, assessments, findings)
    collected: dict[str, int] = defaultdict(int)
    tolls = set()
    for toll in conn.execute(select(TOLL).order_by(TOLL.c.period_id, TOLL.c.vehicle_id)):
        tolls.add((toll.period_id, toll.vehicle_id))
        name = f"toll {toll.period_id}/{toll.vehicle_id}"
        _check_toll_references(name, toll, statuses, codes, by_id, findings)
        _check_committed_deadline(name, toll, periods, by_id, findings)
        if toll.charged_tokens != charges[(toll.period_id, toll.vehicle_id)]:
            findings.add(
                f"{name}: charged {toll.charged_tokens}, assessments sum to "
                f"{charges[(toll.period_id, toll.vehicle_id)]}"
            )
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
    for period_id, vehicle_id in sorted(charges.keys() - tolls):
        findings.add(f"assessment of {vehicle_id} in {period_id}: no such toll")
    for period_id, tokens in sorted(collected.items()):
        if pool_moves.get(f"{period_id}:pool", 0) != tokens:
            findings.add(
                f"period {period_id}: {tokens} tokens charged, "
                f"{pool_moves.get(f'{period_id}:pool', 0)} moved to the pool"
            )


def _check_toll_references(
    name: str,
    toll: Any,
    statuses: dict[str, str],
    codes: dict[int, str],
    by_id: dict[str, dict[str, Any]],
    findings: Findings,
) -> None:
    """What the tolls' foreign keys checked before migration 0014, and more: the period
    exists, the account is the vehicle's wallet, the commit is a pending transfer of the
    toll from that wallet."""
    if toll.period_id not in statuses:
        findings.add(f"{name}: no such period")
    if codes.get(toll.account_id) != f"wallet:{toll.vehicle_id}":
        findings.add(f"{name}: account {toll.account_id} is not wallet:{toll.vehicle_id}")
    if toll.pending_transfer_id is None:
        return
    commit = by_id.get(toll.pending_transfer_id)
    if (
        commit is None
        or commit["kind"] != TransferKind.PENDING
        or commit["debit_account_id"] != toll.account_id
        or commit["amount_tokens"] != toll.toll_tokens
    ):
        findings.add(f"{name}: {toll.pending_transfer_id} is not the pending commit of its toll")


def _check_committed_deadline(
    name: str,
    toll: Any,
    periods: dict[str, Any],
    by_id: dict[str, dict[str, Any]],
    findings: Findings,
) -> None:
    """The period's deadline is the one its tolls committed to: each commit carries it in
    the journal (periods opened before migration 0016 carry none). A deadline moved in
    the periods table alone is caught here."""
    commit = by_id.get(toll.pending_transfer_id or "")
    period = periods.get(toll.period_id)
    if commit is None or period is None or commit["expires_at_us"] is None:
        return
    if commit["expires_at_us"] != period.expires_at_us:
        findings.add(
            f"{name}: the period's deadline {period.expires_at_us} is not the one its toll "
            f"committed to ({commit['expires_at_us']})"
        )


def _check_deadlines(
    periods: dict[str, Any], assessments: list[dict[str, Any]], findings: Findings
) -> None:
    """No charge at or past a period's deadline, and no close either."""
    late = {
        row["period_id"]
        for row in assessments
        if row["period_id"] in periods
        and row["created_at_us"] >= periods[row["period_id"]].expires_at_us
    }
    for period_id in sorted(late):
        findings.add(f"period {period_id}: an assessment is dated at or past its deadline")
    for period_id, period in sorted(periods.items()):
        if period.status == PeriodStatus.CLOSED and period.resolved_at_us >= period.expires_at_us:
            findings.add(f"period {period_id}: closed at or past its deadline")


def _expected_resolution(status: str | None, charged_tokens: int) -> tuple[str, int] | None:
    """The (kind, amount) that must resolve a toll; amount -1 means the whole toll."""
    if status == PeriodStatus.CLOSED:
        if charged_tokens > 0:
            return (TransferKind.POST, charged_tokens)
        return (TransferKind.VOID, -1)
    if status == PeriodStatus.EXPIRED:
        return (TransferKind.EXPIRE, -1)
    return None
