"""Read queries shared by the service and by ``verify``; each returns plain values."""

from __future__ import annotations

from typing import Any

from sqlalchemy import ColumnElement, Connection, Table, and_, bindparam, case, func, select, update

from ledger.models import Account, Assessment, Period, PeriodStatus, PeriodToll, Transfer
from ledger.schemas import (
    AccountEntryRecord,
    AccountRecord,
    ChargedAssessment,
    ControllerState,
    ControllerTickRecord,
    PeriodRecord,
    RecordPage,
    Settlement,
    TollRecord,
    TransferRecord,
)

ACCOUNT: Table = Account.__table__  # type: ignore[assignment]
TRANSFER: Table = Transfer.__table__  # type: ignore[assignment]
ASSESSMENT: Table = Assessment.__table__  # type: ignore[assignment]
TOLL: Table = PeriodToll.__table__  # type: ignore[assignment]
PERIOD: Table = Period.__table__  # type: ignore[assignment]

_ACCOUNT_FIELDS = tuple(AccountRecord.__dataclass_fields__)
_TRANSFER_FIELDS = tuple(TransferRecord.__dataclass_fields__)
_ASSESSMENT_FIELDS = tuple(ChargedAssessment.__dataclass_fields__)


def account_read(row: Any) -> AccountRecord:
    return AccountRecord(**{name: row[name] for name in _ACCOUNT_FIELDS})


def transfer_read(row: Any) -> TransferRecord:
    return TransferRecord(**{name: row[name] for name in _TRANSFER_FIELDS})


def assessment_read(row: Any) -> ChargedAssessment:
    return ChargedAssessment(**{name: row[name] for name in _ASSESSMENT_FIELDS})


def entry_read(transfer: TransferRecord, account_id: int) -> AccountEntryRecord:
    """A transfer as the history of one of its two accounts shows it."""
    debit = transfer.debit_account_id == account_id
    assert debit or transfer.credit_account_id == account_id
    return AccountEntryRecord(
        seq=transfer.seq,
        transfer_id=transfer.id,
        kind=transfer.kind,
        side="debit" if debit else "credit",
        amount_tokens=transfer.amount_tokens,
        counterparty_account_id=transfer.credit_account_id if debit else transfer.debit_account_id,
        pending_id=transfer.pending_id,
        period_id=transfer.period_id,
        created_at_us=transfer.created_at_us,
        balance_after_tokens=(
            transfer.debit_balance_after_tokens if debit else transfer.credit_balance_after_tokens
        ),
        available_after_tokens=(
            transfer.debit_available_after_tokens
            if debit
            else transfer.credit_available_after_tokens
        ),
    )


def account_by_code(conn: Connection, code: str) -> AccountRecord | None:
    row = conn.execute(select(ACCOUNT).where(ACCOUNT.c.code == code)).mappings().first()
    return None if row is None else account_read(row)


def account_ids(conn: Connection, codes: list[str]) -> dict[str, int]:
    rows = conn.execute(select(ACCOUNT.c.code, ACCOUNT.c.id).where(ACCOUNT.c.code.in_(codes)))
    return {row.code: row.id for row in rows}


def transfer_by_id(conn: Connection, transfer_id: str) -> TransferRecord | None:
    row = conn.execute(select(TRANSFER).where(TRANSFER.c.id == transfer_id)).mappings().first()
    return None if row is None else transfer_read(row)


def period_tolls(conn: Connection, period_id: str) -> dict[str, Any]:
    rows = conn.execute(select(TOLL).where(TOLL.c.period_id == period_id)).all()
    return {row.vehicle_id: row for row in rows}


def period_read(conn: Connection, period_id: str) -> PeriodRecord | None:
    period = conn.execute(select(Period.__table__).where(Period.id == period_id)).first()
    if period is None:
        return None
    tolls = sorted(period_tolls(conn, period_id).values(), key=lambda t: t.vehicle_id)
    return PeriodRecord(
        id=period.id,
        status=period.status,
        opened_at_us=period.opened_at_us,
        expires_at_us=period.expires_at_us,
        resolved_at_us=period.resolved_at_us,
        last_k=period.last_k,
        redistribute=period.redistribute,
        tolls=tuple(
            TollRecord(
                t.vehicle_id, t.is_human, t.toll_tokens, t.charged_tokens, t.pending_transfer_id
            )
            for t in tolls
        ),
    )


def open_trips(conn: Connection, vehicle_ids: list[str], now_us: int) -> dict[str, list[str]]:
    """Each driver's open periods before their deadline, the latest opened first."""
    rows = conn.execute(
        select(PeriodToll.vehicle_id, Period.id)
        .join(Period, Period.id == PeriodToll.period_id)
        .where(
            PeriodToll.vehicle_id.in_(vehicle_ids),
            Period.status == PeriodStatus.OPEN,
            Period.expires_at_us > now_us,
        )
        .order_by(Period.opened_at_us.desc(), Period.id)
    )
    found: dict[str, list[str]] = {}
    for vehicle_id, period_id in rows:
        found.setdefault(vehicle_id, []).append(period_id)
    return found


def update_charged(conn: Connection, period_id: str, params: list[dict[str, Any]]) -> None:
    conn.execute(
        update(TOLL)
        .where(and_(TOLL.c.period_id == period_id, TOLL.c.vehicle_id == bindparam("b_vehicle_id")))
        .values(charged_tokens=bindparam("b_charged")),
        params,
    )


def tick_rows(
    conn: Connection, period_id: str, k: int, maneuver_id: str = ""
) -> list[ChargedAssessment]:
    rows = conn.execute(
        select(ASSESSMENT)
        .where(
            ASSESSMENT.c.period_id == period_id,
            ASSESSMENT.c.maneuver_id == maneuver_id,
            ASSESSMENT.c.k == k,
        )
        .order_by(ASSESSMENT.c.seq)
    ).mappings()
    return [assessment_read(row) for row in rows]


def last_k(conn: Connection, period_id: str, maneuver_id: str) -> int | None:
    """The last tick of the maneuver assessed in the period (None: none yet)."""
    found: int | None = conn.execute(
        select(func.max(ASSESSMENT.c.k)).where(
            ASSESSMENT.c.period_id == period_id, ASSESSMENT.c.maneuver_id == maneuver_id
        )
    ).scalar()
    return found


def settlement(conn: Connection, period_id: str) -> Settlement:
    period = conn.execute(select(Period.status).where(Period.id == period_id)).scalar_one()
    tolls = [t for t in period_tolls(conn, period_id).values() if t.pending_transfer_id]
    shares = conn.execute(
        select(TRANSFER.c.id, TRANSFER.c.amount_tokens).where(
            TRANSFER.c.period_id == period_id, TRANSFER.c.id.like(f"{period_id}:share:%")
        )
    ).all()
    if period == PeriodStatus.CLOSED:
        charged = {t.vehicle_id: t.charged_tokens for t in tolls}
        refunded = {t.vehicle_id: t.toll_tokens - t.charged_tokens for t in tolls}
    elif period == PeriodStatus.EXPIRED:
        charged = {t.vehicle_id: 0 for t in tolls}
        refunded = {t.vehicle_id: t.toll_tokens for t in tolls}
    else:
        charged = {t.vehicle_id: t.charged_tokens for t in tolls}
        refunded = {}
    redistributed = {row.id.rsplit(":", 1)[1]: row.amount_tokens for row in shares}
    return Settlement(period_id, period, charged, refunded, redistributed)


def controller_state(conn: Connection, period_id: str | None) -> ControllerState | None:
    if period_id is None:
        period_id = conn.execute(
            select(ASSESSMENT.c.period_id).order_by(ASSESSMENT.c.seq.desc()).limit(1)
        ).scalar()
        if period_id is None:
            return None
    # each driver's latest assessment in the period, whatever maneuver it was in
    last = (
        select(func.max(ASSESSMENT.c.seq).label("seq"))
        .where(ASSESSMENT.c.period_id == period_id)
        .group_by(ASSESSMENT.c.vehicle_id)
        .subquery()
    )
    rows = conn.execute(
        select(ASSESSMENT).join(last, ASSESSMENT.c.seq == last.c.seq).order_by(ASSESSMENT.c.seq)
    ).all()
    if not rows:
        return None
    latest = max(rows, key=lambda row: row.seq)
    return ControllerState(
        period_id=period_id,
        maneuver_id=latest.maneuver_id,
        k=latest.k,
        global_cost=latest.global_cost,
        individual_cost={row.vehicle_id: row.individual_cost for row in rows},
        compliance_avg={row.vehicle_id: row.compliance_avg for row in rows},
        compliance_probability={row.vehicle_id: row.compliance_probability for row in rows},
        last_k_by_vehicle={row.vehicle_id: row.k for row in rows},
        seq=latest.seq,
    )


def controller_history(
    conn: Connection, period_id: str, after_k: int, limit: int, maneuver_id: str | None = None
) -> RecordPage[ControllerTickRecord]:
    """C(k) per (k, maneuver) in that order; a page holds whole k's (all the maneuvers of
    one k even past ``limit``), so that ``after_k`` goes on without losing a tick."""
    where = [ASSESSMENT.c.period_id == period_id, ASSESSMENT.c.k > after_k]
    if maneuver_id is not None:
        where.append(ASSESSMENT.c.maneuver_id == maneuver_id)

    def ticks(*more: ColumnElement[bool], top: int | None = None) -> list[ControllerTickRecord]:
        query = (
            select(
                ASSESSMENT.c.k,
                ASSESSMENT.c.maneuver_id,
                func.min(ASSESSMENT.c.global_cost).label("global_cost"),
            )
            .where(*where, *more)
            .group_by(ASSESSMENT.c.k, ASSESSMENT.c.maneuver_id)
            .order_by(ASSESSMENT.c.k, ASSESSMENT.c.maneuver_id)
        )
        rows = conn.execute(query if top is None else query.limit(top)).all()
        return [ControllerTickRecord(row.k, row.global_cost, row.maneuver_id) for row in rows]

    items = ticks(top=limit + 1)
    if len(items) <= limit:
        return RecordPage(items, None)
    cut = items[limit].k  # the first k left out, perhaps in part
    whole = [item for item in items[:limit] if item.k < cut]
    if not whole:  # one k fills the page: all of it
        whole = ticks(ASSESSMENT.c.k == cut)
    return RecordPage(whole, whole[-1].k)


def transfers_page(
    conn: Connection, where: ColumnElement[bool], after_seq: int, limit: int
) -> RecordPage[TransferRecord]:
    rows = conn.execute(
        select(TRANSFER)
        .where(where, TRANSFER.c.seq > after_seq)
        .order_by(TRANSFER.c.seq)
        .limit(limit)
    ).mappings()
    items = [transfer_read(row) for row in rows]
    return RecordPage(items, items[-1].seq if len(items) == limit else None)


def assessments_page(
    conn: Connection, period_id: str, after_seq: int, limit: int
) -> RecordPage[ChargedAssessment]:
    rows = conn.execute(
        select(ASSESSMENT)
        .where(ASSESSMENT.c.period_id == period_id, ASSESSMENT.c.seq > after_seq)
        .order_by(ASSESSMENT.c.seq)
        .limit(limit)
    ).mappings()
    items = [assessment_read(row) for row in rows]
    return RecordPage(items, items[-1].seq if len(items) == limit else None)


def totals(conn: Connection) -> dict[str, int]:
    names = (
        "debits_pending_tokens",
        "debits_posted_tokens",
        "credits_pending_tokens",
        "credits_posted_tokens",
    )
    row = conn.execute(
        select(*(func.coalesce(func.sum(ACCOUNT.c[name]), 0).label(name) for name in names))
    ).one()
    return {name: int(row._mapping[name]) for name in names}


def toll_totals(conn: Connection) -> dict[str, int]:
    """Over every human driver's toll the ledger holds: committed, forfeited (charged so
    far, in an open period) and refunded (what a resolved period gave back)."""
    resolved = PERIOD.c.status != PeriodStatus.OPEN
    row = conn.execute(
        select(
            func.coalesce(func.sum(TOLL.c.toll_tokens), 0).label("committed"),
            func.coalesce(func.sum(TOLL.c.charged_tokens), 0).label("forfeited"),
            func.coalesce(
                func.sum(case((resolved, TOLL.c.toll_tokens - TOLL.c.charged_tokens), else_=0)),
                0,
            ).label("refunded"),
        )
        .select_from(TOLL.join(PERIOD, PERIOD.c.id == TOLL.c.period_id))
        .where(TOLL.c.is_human.is_(True))
    ).one()
    return {
        "committed_tokens": int(row.committed),
        "forfeited_tokens": int(row.forfeited),
        "refunded_tokens": int(row.refunded),
    }
