"""The life cycle of a driving period, inside one write transaction (``WriteTx``).

open: each human driver commits its toll (a pending transfer wallet -> escrow); assess:
one row per driver per tick, charged by the period's frozen ``ChargeRule``; close: the
charges are posted and moved to the pool, the rest voided back (optionally the pool is
shared out); expire: every toll goes back in full. Each function is idempotent by its key
(period id, or period id and tick), so a retried transaction is harmless. The arguments
are checked by ``ledger.service.Ledger``, which runs these in its transactions.

Deadlines hold: from ``expires_at_us`` on, a period takes no charge (``PeriodExpired``),
and closing it expires it instead (every toll back, nothing charged).

This is the SQLite path; ``ledger/sql/`` does the same on PostgreSQL.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import insert, select, update

from ledger import queries
from ledger.accounts import ESCROW, POOL, wallet_code
from ledger.errors import (
    IdempotencyConflict,
    InvalidInput,
    NotFound,
    OutOfOrder,
    PeriodClosed,
    PeriodExpired,
)
from ledger.models import (
    Assessment,
    PendingTimeout,
    Period,
    PeriodStatus,
    PeriodToll,
    Transfer,
    TransferKind,
)
from ledger.postings import LockedAccount, WriteTx
from ledger.rules import MAX_ABS_COST, ChargeRule, redistribution_shares
from ledger.schemas import (
    AssessmentRow,
    ChargedAssessment,
    ExpiredRecord,
    PeriodRecord,
    Settlement,
    TickResult,
)
from ledger.transfers import expire_pending
from ledger.validation import MAX_PARTICIPANTS, check_float, check_id

TICK_FIELDS = ("individual_cost", "compliance", "compliance_avg", "compliance_probability", "error")
"""The per-driver values a replayed tick must repeat, in the order a conflict names them."""


def open_period(
    tx: WriteTx,
    period_id: str,
    tolls: Mapping[str, int],
    rule: ChargeRule,
    redistribute: bool,
    timeout_s: float,
) -> PeriodRecord:
    """Open the period (or return it, opened before with the same tolls)."""
    existing = queries.period_read(tx.conn, period_id)
    if existing is not None:
        check_same_tolls(existing, tolls)
        return existing
    wallets = tx.lock_accounts([wallet_code(vehicle_id) for vehicle_id in sorted(tolls)])
    committed = {
        vehicle_id: (toll if wallets[wallet_code(vehicle_id)].is_human else 0)
        for vehicle_id, toll in tolls.items()
    }
    deadline_us = _insert_period(tx, period_id, rule, redistribute, timeout_s)
    escrow = tx.lock_accounts([ESCROW])[ESCROW]
    toll_rows = []
    for vehicle_id in sorted(committed):
        wallet = wallets[wallet_code(vehicle_id)]
        pending_id = None
        if committed[vehicle_id] > 0:
            pending_id = f"{period_id}:commit:{vehicle_id}"
            # the commit carries the period's deadline into the journal (its hash covers
            # it): a deadline moved in the periods table is a finding of verify()
            tx.add(
                pending_id,
                TransferKind.PENDING,
                wallet,
                escrow,
                committed[vehicle_id],
                period_id=period_id,
                expires_at_us=deadline_us,
                timed=False,
            )
        toll_rows.append(_toll_row(period_id, wallet, committed[vehicle_id], pending_id))
    tx.flush()
    tx.conn.execute(insert(PeriodToll), toll_rows)
    found = queries.period_read(tx.conn, period_id)
    assert found is not None
    return found


def check_same_tolls(existing: PeriodRecord, tolls: Mapping[str, int]) -> None:
    """Conflict, naming the first difference, unless ``tolls`` repeat the stored ones."""
    stored = {toll.vehicle_id: toll for toll in existing.tolls}
    if set(stored) != set(tolls):
        raise IdempotencyConflict(
            f"period {existing.id} was opened with participants {sorted(stored)}",
            field="participants",
        )
    for vehicle_id in sorted(tolls):
        toll = stored[vehicle_id]
        wanted = tolls[vehicle_id] if toll.is_human else 0
        if toll.toll_tokens != wanted:
            raise IdempotencyConflict(
                f"period {existing.id} was opened with toll_tokens {toll.toll_tokens} "
                f"for {vehicle_id}, not {wanted}",
                field=f"toll_tokens of {vehicle_id}",
            )


def _insert_period(
    tx: WriteTx, period_id: str, rule: ChargeRule, redistribute: bool, timeout_s: float
) -> int:
    """The period's row; its deadline."""
    deadline_us = tx.now_us + int(timeout_s * 1_000_000)
    tx.conn.execute(
        insert(Period).values(
            id=period_id,
            status=PeriodStatus.OPEN,
            opened_at_us=tx.now_us,
            expires_at_us=deadline_us,
            resolved_at_us=None,
            last_k=None,
            charge_fraction_per_tick=rule.charge_fraction_per_tick,
            deviation_exponent=rule.deviation_exponent,
            cost_weight=rule.cost_weight,
            redistribute=redistribute,
        )
    )
    return deadline_us


def record_tick(
    tx: WriteTx,
    period_id: str,
    k: int,
    global_cost: float,
    inputs: list[AssessmentRow],
    maneuver_id: str = "",
) -> TickResult:
    """Append tick k of the maneuver (of none: "") and charge it; a replay returns the
    first result. A period is a trip: its maneuvers number their ticks each from 0, and
    each maneuver's ticks come in order."""
    period = tx.conn.execute(select(Period).where(Period.id == period_id)).first()
    if period is None:
        raise NotFound(f"unknown period {period_id}")
    stored = queries.tick_rows(tx.conn, period_id, k, maneuver_id)
    if stored:
        return _replay_tick(period_id, k, global_cost, inputs, stored, maneuver_id)
    if period.status != PeriodStatus.OPEN:
        raise PeriodClosed(f"period {period_id} is {period.status}")
    if tx.now_us >= period.expires_at_us:
        raise PeriodExpired(f"period {period_id} passed its deadline: it takes no charge")
    last = queries.last_k(tx.conn, period_id, maneuver_id)
    if last is not None and k <= last:
        raise OutOfOrder(f"tick {k}{_of(maneuver_id)} is not after the last tick {last}")
    return _append_tick(tx, period, k, global_cost, inputs, maneuver_id)


def record_ticks(
    tx: WriteTx,
    k: int,
    global_cost: float,
    items: dict[str, list[AssessmentRow]],
    maneuver_id: str,
) -> dict[str, TickResult | None]:
    """Tick k of the maneuver in each listed period, in this one transaction; a period
    closed or past its deadline is refused before anything of it is written, and takes
    none (None)."""
    found: dict[str, TickResult | None] = {}
    for period_id, rows in items.items():
        try:
            found[period_id] = record_tick(tx, period_id, k, global_cost, rows, maneuver_id)
        except PeriodClosed:  # (PeriodExpired too) raised before the period's writes
            found[period_id] = None
    return found


def _of(maneuver_id: str) -> str:
    return f" of maneuver {maneuver_id}" if maneuver_id else ""


def _append_tick(
    tx: WriteTx,
    period: Any,
    k: int,
    global_cost: float,
    inputs: list[AssessmentRow],
    maneuver_id: str,
) -> TickResult:
    tolls = queries.period_tolls(tx.conn, period.id)
    unknown = sorted(row.vehicle_id for row in inputs if row.vehicle_id not in tolls)
    if unknown:
        raise NotFound(f"not participants of {period.id}: {', '.join(unknown[:10])}")
    rule = ChargeRule(
        period.charge_fraction_per_tick, period.deviation_exponent, period.cost_weight
    )
    charges: dict[str, int] = {}
    records = []
    for row in inputs:
        toll = tolls[row.vehicle_id]
        charge = rule.charge_tokens(
            toll.toll_tokens, toll.charged_tokens, row.compliance, row.individual_cost
        )
        charges[row.vehicle_id] = charge
        record: dict[str, Any] = {
            "period_id": period.id,
            "vehicle_id": row.vehicle_id,
            "maneuver_id": maneuver_id,
            "k": k,
            "global_cost": global_cost,
            "individual_cost": row.individual_cost,
            "compliance": row.compliance,
            "compliance_avg": row.compliance_avg,
            "compliance_probability": row.compliance_probability,
            "error": row.error,
            "charge_tokens": charge,
            "created_at_us": tx.now_us,
        }
        tx.journal.append_assessment(record)
        records.append(record)
    tx.conn.execute(insert(Assessment), records)
    charged = [
        {"b_vehicle_id": vehicle_id, "b_charged": tolls[vehicle_id].charged_tokens + charge}
        for vehicle_id, charge in charges.items()
        if charge > 0
    ]
    if charged:
        queries.update_charged(tx.conn, period.id, charged)
    tx.conn.execute(update(Period).where(Period.id == period.id).values(last_k=k))
    return TickResult(period.id, k, charges, maneuver_id)


def _replay_tick(
    period_id: str,
    k: int,
    global_cost: float,
    inputs: list[AssessmentRow],
    stored: list[ChargedAssessment],
    maneuver_id: str,
) -> TickResult:
    """The first result of a replayed tick, or a conflict naming the first difference."""
    have = {row.vehicle_id: row for row in stored}
    wanted = {row.vehicle_id: row for row in inputs}

    def conflict(name: str, detail: str) -> IdempotencyConflict:
        return IdempotencyConflict(
            f"tick {k}{_of(maneuver_id)} of {period_id} was recorded with {detail}", field=name
        )

    if set(have) != set(wanted):
        raise conflict("participants", f"participants {sorted(have)}")
    if stored[0].global_cost != global_cost:
        raise conflict("global_cost", f"global_cost {stored[0].global_cost!r}")
    for vehicle_id in sorted(have):
        for name in TICK_FIELDS:
            value = getattr(have[vehicle_id], name)
            if value != getattr(wanted[vehicle_id], name):
                raise conflict(f"{name} of {vehicle_id}", f"{name} {value!r} for {vehicle_id}")
    return TickResult(
        period_id, k, {row.vehicle_id: row.charge_tokens for row in stored}, maneuver_id
    )


def close_period(tx: WriteTx, period_id: str) -> Settlement:
    """Settle an open period; closing a closed period returns its settlement.

    Past the deadline a period is not settled: it is expired (every toll back), and
    closing it returns that expiry, now or later.
    """
    period = tx.conn.execute(select(Period).where(Period.id == period_id)).first()
    if period is None:
        raise NotFound(f"unknown period {period_id}")
    overdue = tx.now_us >= period.expires_at_us
    if period.status == PeriodStatus.CLOSED:
        return queries.settlement(tx.conn, period_id)
    if period.status == PeriodStatus.EXPIRED and overdue:
        return queries.settlement(tx.conn, period_id)
    if period.status != PeriodStatus.OPEN:
        raise PeriodClosed(f"period {period_id} is {period.status}")
    if overdue:
        _expire(tx, period_id)
    else:
        _settle(tx, period)
    return queries.settlement(tx.conn, period_id)


def _settle(tx: WriteTx, period: Any) -> None:
    tolls = queries.period_tolls(tx.conn, period.id)
    tx.lock_account_ids([t.account_id for t in tolls.values()])
    escrow, pool = (tx.lock_accounts([ESCROW, POOL])[code] for code in (ESCROW, POOL))
    # An open period's tolls are unresolved: only the period resolves them, and
    # the UNIQUE pending_id would refuse a second resolution anyway.
    pendings = _toll_pendings(tolls, escrow)
    collected_tokens = 0
    kept_tokens: dict[str, int] = {}
    for vehicle_id, toll in sorted(tolls.items()):
        if toll.pending_transfer_id is None:
            continue
        wallet = tx.account_by_id(toll.account_id)
        pending = pendings[toll.pending_transfer_id]
        if toll.charged_tokens > 0:
            tx.add(
                f"{period.id}:post:{vehicle_id}",
                TransferKind.POST,
                wallet,
                escrow,
                toll.charged_tokens,
                pending=pending,
                period_id=period.id,
            )
        else:
            tx.add(
                f"{period.id}:void:{vehicle_id}",
                TransferKind.VOID,
                wallet,
                escrow,
                toll.toll_tokens,
                pending=pending,
                period_id=period.id,
            )
        collected_tokens += toll.charged_tokens
        kept_tokens[vehicle_id] = toll.toll_tokens - toll.charged_tokens
    if collected_tokens > 0:
        tx.add(
            f"{period.id}:pool",
            TransferKind.SINGLE,
            escrow,
            pool,
            collected_tokens,
            period_id=period.id,
        )
    if period.redistribute:
        shares = redistribution_shares(collected_tokens, kept_tokens)
        for vehicle_id, share in shares.items():
            wallet = tx.account_by_id(tolls[vehicle_id].account_id)
            tx.add(
                f"{period.id}:share:{vehicle_id}",
                TransferKind.SINGLE,
                pool,
                wallet,
                share,
                period_id=period.id,
            )
    tx.flush()
    _mark_resolved(tx, period.id, PeriodStatus.CLOSED)


def expire_period(tx: WriteTx, period_id: str) -> Settlement:
    """Expire an open period now (an expired one returns its settlement)."""
    period = tx.conn.execute(select(Period).where(Period.id == period_id)).first()
    if period is None:
        raise NotFound(f"unknown period {period_id}")
    if period.status == PeriodStatus.EXPIRED:
        return queries.settlement(tx.conn, period_id)
    if period.status != PeriodStatus.OPEN:
        raise PeriodClosed(f"period {period_id} is {period.status}")
    _expire(tx, period_id)
    return queries.settlement(tx.conn, period_id)


def expire_due(tx: WriteTx, limit: int) -> ExpiredRecord:
    """Expire up to ``limit`` open periods and up to ``limit`` client pending transfers
    past their deadline, oldest deadline first."""
    due = list(
        tx.conn.execute(
            select(Period.id)
            .where(Period.status == PeriodStatus.OPEN)
            .where(Period.expires_at_us <= tx.now_us)
            .order_by(Period.expires_at_us, Period.id)
            .limit(limit)
        ).scalars()
    )
    for period_id in due:
        _expire(tx, period_id)
    pendings = [
        dict(row)
        for row in tx.conn.execute(
            select(*Transfer.__table__.columns)
            .join(PendingTimeout, PendingTimeout.pending_id == Transfer.id)
            .where(PendingTimeout.expires_at_us <= tx.now_us)
            .order_by(PendingTimeout.expires_at_us, PendingTimeout.pending_id)
            .limit(limit)
        ).mappings()
    ]
    for pending in pendings:
        expire_pending(tx, pending)
    tx.flush()
    return ExpiredRecord(due, [pending["id"] for pending in pendings])


def _expire(tx: WriteTx, period_id: str) -> None:
    tolls = queries.period_tolls(tx.conn, period_id)
    tx.lock_account_ids([t.account_id for t in tolls.values()])
    escrow = tx.lock_accounts([ESCROW])[ESCROW]
    pendings = _toll_pendings(tolls, escrow)
    for vehicle_id, toll in sorted(tolls.items()):
        if toll.pending_transfer_id is None:
            continue
        wallet = tx.account_by_id(toll.account_id)
        tx.add(
            f"{period_id}:expire:{vehicle_id}",
            TransferKind.EXPIRE,
            wallet,
            escrow,
            toll.toll_tokens,
            pending=pendings[toll.pending_transfer_id],
            period_id=period_id,
        )
    tx.flush()
    _mark_resolved(tx, period_id, PeriodStatus.EXPIRED)


def _toll_row(
    period_id: str, wallet: LockedAccount, toll_tokens: int, pending_id: str | None
) -> dict[str, Any]:
    assert wallet.vehicle_id is not None
    return {
        "period_id": period_id,
        "vehicle_id": wallet.vehicle_id,
        "account_id": wallet.id,
        "is_human": wallet.is_human,
        "toll_tokens": toll_tokens,
        "charged_tokens": 0,
        "pending_transfer_id": pending_id,
    }


def _toll_pendings(tolls: Mapping[str, Any], escrow: LockedAccount) -> dict[str, dict[str, Any]]:
    """The pending transfers of a period's tolls, rebuilt from the toll rows."""
    return {
        toll.pending_transfer_id: {
            "id": toll.pending_transfer_id,
            "kind": TransferKind.PENDING,
            "debit_account_id": toll.account_id,
            "credit_account_id": escrow.id,
            "amount_tokens": toll.toll_tokens,
        }
        for toll in tolls.values()
        if toll.pending_transfer_id is not None
    }


def _mark_resolved(tx: WriteTx, period_id: str, status: str) -> None:
    tx.conn.execute(
        update(Period).where(Period.id == period_id).values(status=status, resolved_at_us=tx.now_us)
    )


def _plain_row(raw: AssessmentRow) -> AssessmentRow | None:
    """The row as ``check_rows`` would give it, when its values are floats in range (as
    the planner's always are), or None: the per-field checks then say what is wrong."""
    c, m, mb, p, e = (
        raw.individual_cost,
        raw.compliance,
        raw.compliance_avg,
        raw.compliance_probability,
        raw.error,
    )
    if not (type(c) is type(m) is type(mb) is type(p) is type(e) is float):
        return None
    if not (
        -MAX_ABS_COST <= c <= MAX_ABS_COST
        and 0.0 <= m <= 1.0
        and 0.0 <= mb <= 1.0
        and 0.0 <= p <= 1.0
        and 0.0 <= e < math.inf
    ):
        return None  # NaN fails every comparison
    vehicle_id = check_id(raw.vehicle_id, "vehicle_id")
    # + 0.0 as check_float: -0.0 is stored and hashed as 0.0
    return AssessmentRow(vehicle_id, c + 0.0, m + 0.0, mb + 0.0, p + 0.0, e + 0.0)


def check_rows(rows: Sequence[AssessmentRow | Mapping[str, Any]]) -> list[AssessmentRow]:
    """The rows of one tick, validated (see ``ledger.validation``)."""
    if isinstance(rows, str | bytes) or not isinstance(rows, Sequence):
        raise InvalidInput("rows must be a sequence of assessment rows")
    if not 1 <= len(rows) <= MAX_PARTICIPANTS:
        raise InvalidInput(f"a tick has 1 to {MAX_PARTICIPANTS} rows, got {len(rows)}")
    checked = []
    for raw in rows:
        if isinstance(raw, Mapping):
            raw = AssessmentRow.from_mapping(raw)
        if not isinstance(raw, AssessmentRow):
            raise InvalidInput(f"not an assessment row: {raw!r}")
        fast = _plain_row(raw)
        if fast is not None:
            checked.append(fast)
            continue
        checked.append(
            AssessmentRow(
                vehicle_id=check_id(raw.vehicle_id, "vehicle_id"),
                individual_cost=check_float(
                    raw.individual_cost, "c_i", low=-MAX_ABS_COST, high=MAX_ABS_COST
                ),
                compliance=check_float(raw.compliance, "M_i", low=0.0, high=1.0),
                compliance_avg=check_float(raw.compliance_avg, "Mbar_i", low=0.0, high=1.0),
                compliance_probability=check_float(
                    raw.compliance_probability, "P_i", low=0.0, high=1.0
                ),
                error=check_float(raw.error, "error", low=0.0),
            )
        )
    vehicle_ids = [row.vehicle_id for row in checked]
    if len(set(vehicle_ids)) != len(vehicle_ids):
        raise InvalidInput("a tick lists a vehicle more than once")
    return checked
