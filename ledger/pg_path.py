"""The PostgreSQL path: each write operation is one statement, one round trip.

Every call is ``SELECT * FROM ledger_<operation>(...)`` on an autocommit connection:
the function runs in the statement's own transaction, so there is no BEGIN and no
COMMIT to send, and nothing is held between round trips. The functions
(``ledger/sql/``) raise P0001 with the
``ledger.errors`` class name in HINT on an expected failure; ``_translate`` turns that
back into the exception. A transient failure (lost connection, deadlock, serialization)
is retried a bounded number of times: every operation is idempotent by its key.
Arrays go in the binary format (``%(name)b``): a tick's six arrays cost the client a
sixth of the text format's time, and a float arrives as its exact bits.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from sqlalchemy import Connection, Engine
from sqlalchemy.exc import DBAPIError

from db import direct, transactions
from db.unit import Call, Part
from ledger import errors, functions, postings
from ledger.combine import Combiner
from ledger.errors import StoreError, Unavailable
from ledger.rules import ChargeRule
from ledger.schemas import (
    AssessmentRow,
    BlockRecord,
    ExpiredRecord,
    PeriodRecord,
    Settlement,
    TickResult,
    TollRecord,
    TransferOrder,
    TransferRecord,
)
from ledger.transfers import timeout_us

R = TypeVar("R")

_ERRORS: dict[str, type[StoreError]] = {
    name: getattr(errors, name)
    for name in errors.__all__
    if isinstance(getattr(errors, name), type) and issubclass(getattr(errors, name), StoreError)
}

_APPLY = (
    "SELECT * FROM ledger_apply_transfers(%(ids)b::text[], %(kinds)b::text[],"
    " %(debits)b::text[], %(credits)b::text[], %(amounts)b::bigint[], %(pendings)b::text[],"
    " %(timeouts)b::bigint[], %(now)s, %(max)s)"
)
_APPLY_ONE = (
    "SELECT * FROM ledger_apply_one(%(id)s, %(kind)s, %(debit)s, %(credit)s, %(amount)s,"
    " %(pending)s, %(timeout)s, %(now)s, %(max)s)"
)
_EACH = (
    "SELECT * FROM ledger_apply_each(%(ids)b::text[], %(kinds)b::text[],"
    " %(debits)b::text[], %(credits)b::text[], %(amounts)b::bigint[], %(pendings)b::text[],"
    " %(timeouts)b::bigint[], %(now)s, %(max)s)"
)
_OPEN = (
    "SELECT * FROM ledger_open_period(%(period)s, %(vehicles)b::text[], %(tolls)b::bigint[],"
    " %(fraction)s, %(exponent)s, %(weight)s, %(redistribute)s, %(timeout)s, %(now)s,"
    " %(max)s)"
)
_TICK = (
    "SELECT * FROM ledger_record_tick(%(period)s, %(maneuver)s, %(k)s, %(cost)s,"
    " %(vehicles)b::text[],"
    " %(c)b::float8[], %(m)b::float8[], %(mbar)b::float8[], %(p)b::float8[],"
    " %(e)b::float8[], %(now)s)"
)
_TICKS = (
    "SELECT * FROM ledger_record_ticks(%(l_maneuver)s, %(l_k)s, %(l_cost)s,"
    " %(l_periods)b::text[], %(l_vehicles)b::text[], %(l_c)b::float8[], %(l_m)b::float8[],"
    " %(l_mbar)b::float8[], %(l_p)b::float8[], %(l_e)b::float8[], %(l_now)s)"
)
BATCH_CALL = (
    "ledger_record_batch({saved}, %(l_maneuvers)b::text[], %(l_ks)b::int[],"
    " %(l_costs)b::float8[], %(l_periods)b::text[], %(l_vehicles)b::text[],"
    " %(l_c)b::float8[], %(l_m)b::float8[], %(l_mbar)b::float8[], %(l_p)b::float8[],"
    " %(l_e)b::float8[], %(l_now)s)"
)
"""Ticks' assessments in every period each is assessed in, as one set-returning call (its
parameters prefixed ``l_``: a registry statement that carries it has its own; each array
one entry per driver's row, so that the calls of many ticks join end to end,
``db.unit.joined_calls``; ``{saved}``: the ids of the maneuvers whose tick the carrying
statement saved, which it fills in: a tick it did not save takes no assessment)."""
_CLOSE = "SELECT * FROM ledger_close_period(%(period)s, %(now)s, %(max)s)"
_EXPIRE = "SELECT * FROM ledger_expire_period(%(period)s, %(now)s, %(max)s)"
_EXPIRE_DUE = "SELECT * FROM ledger_expire_due(%(now)s, %(limit)s, %(max)s)"
_SEAL = "SELECT * FROM ledger_seal(%(now)s, %(max_rows)s)"


class PostgresPath:
    """The ledger's write operations on PostgreSQL."""

    def __init__(self, engine: Engine, clock_us: Callable[[], int]) -> None:
        self.engine = engine
        self._clock_us = clock_us
        self.combiner: Combiner[TransferOrder, TransferRecord] = Combiner(
            lambda item: self._apply([item], clock_us())[0],
            lambda items: self.apply_each(items, clock_us()),
        )

    def install(self, conn: Connection) -> None:
        """The ledger's PL/pgSQL functions, where they are missing."""
        if not functions.installed(conn):
            functions.install(conn)

    def alone(self, part: Part[R]) -> R:
        return part.run(None)  # each function call commits on its own

    def apply_single(self, item: TransferOrder) -> TransferRecord:
        """One transfer, combined with those of concurrent callers (``ledger.combine``)."""
        return self.combiner.submit(item)

    def apply_each(
        self, items: Sequence[TransferOrder], now_us: int
    ) -> list[TransferRecord | BaseException]:
        """Independent transfers in one call: each one's row, or the error it alone met.

        Should the call itself fail on something that is not the database's absence
        (a constraint no check foresaw), each transfer is made alone, so that only its
        own error reaches each caller.
        """
        try:
            rows = self._call(_EACH, _arrays(items, now_us))
        except Unavailable:
            raise
        except StoreError:
            return [self._alone(item, now_us) for item in items]
        assert len(rows) == len(items)
        return [
            _transfer_read(row)
            if row.id is not None
            else _domain_error(row.error_class, row.error_message, row.error_detail)
            or StoreError(row.error_message)
            for row in rows
        ]

    def _alone(self, item: TransferOrder, now_us: int) -> TransferRecord | BaseException:
        try:
            return self._apply([item], now_us)[0]
        except StoreError as exc:
            return exc

    def apply_transfers(self, items: Sequence[TransferOrder]) -> list[TransferRecord]:
        return self._apply(items, self._clock_us())

    def _apply(self, items: Sequence[TransferOrder], now_us: int) -> list[TransferRecord]:
        if len(items) == 1:
            item = items[0]
            one = {
                "id": item.id,
                "kind": item.kind,
                "debit": item.debit_code,
                "credit": item.credit_code,
                "amount": item.amount_tokens,
                "pending": item.pending_id,
                "timeout": timeout_us(item),
                "now": now_us,
                "max": postings.MAX_COUNTER_TOKENS,
            }
            return [_transfer_read(row) for row in self._call(_APPLY_ONE, one)]
        rows = self._call(_APPLY, _arrays(items, now_us))
        assert len(rows) == len(items)
        return [_transfer_read(row) for row in rows]

    def open_period(
        self,
        period_id: str,
        tolls: Mapping[str, int],
        rule: ChargeRule,
        redistribute: bool,
        timeout_s: float,
    ) -> Part[PeriodRecord]:
        """Open the period (in the transaction of the write that carries it, the
        registry's part with it; alone, on its own)."""
        return Part(
            lambda conn: self._open(
                period_id, dict(tolls), rule, redistribute, timeout_s, self._clock_us(), conn
            )
        )

    def _open(
        self,
        period_id: str,
        tolls: dict[str, int],
        rule: ChargeRule,
        redistribute: bool,
        timeout_s: float,
        now_us: int,
        conn: Connection | None,
    ) -> PeriodRecord:
        rows = self._call(
            _OPEN,
            {
                "period": period_id,
                "vehicles": list(tolls),
                "tolls": list(tolls.values()),
                "fraction": rule.charge_fraction_per_tick,
                "exponent": rule.deviation_exponent,
                "weight": rule.cost_weight,
                "redistribute": redistribute,
                "timeout": int(timeout_s * 1_000_000),
                "now": now_us,
                "max": postings.MAX_COUNTER_TOKENS,
            },
            conn,
        )
        return _period_read(period_id, rows)

    def record_ticks(
        self, items: dict[str, list[AssessmentRow]], k: int, cost: float, maneuver: str
    ) -> Part[dict[str, TickResult | None]]:
        """Tick k in each period, in one call; a closed or expired period takes none. The
        part is also the call the save of the tick makes for it (``ticks_call``)."""
        now_us = self._clock_us()

        def run(conn: Connection | None) -> dict[str, TickResult | None]:
            rows = self._call(_TICKS, ticks_params(items, k, cost, maneuver, now_us), conn)
            return ticks_result(rows, k, maneuver)

        return Part(run, self.ticks_call(items, k, cost, maneuver, now_us))

    def ticks_call(
        self, items: dict[str, list[AssessmentRow]], k: int, cost: float, maneuver: str, now_us: int
    ) -> Call:
        """``record_ticks`` as the call the save of a tick makes (``BATCH_CALL``; the
        calls of an instant's ticks joined: one call for all of them)."""
        params = ticks_params(items, k, cost, maneuver, now_us)
        count = len(params["l_vehicles"])
        del params["l_maneuver"], params["l_k"], params["l_cost"]
        params |= {"l_maneuvers": [maneuver] * count, "l_ks": [k] * count}
        return Call(BATCH_CALL, params | {"l_costs": [cost] * count}, _translate)

    def record_tick(
        self,
        period_id: str,
        k: int,
        global_cost: float,
        rows: list[AssessmentRow],
        maneuver_id: str,
    ) -> TickResult:
        found = self._call(
            _TICK,
            {
                "period": period_id,
                "maneuver": maneuver_id,
                "k": k,
                "cost": global_cost,
                "vehicles": [row.vehicle_id for row in rows],
                "c": [row.individual_cost for row in rows],
                "m": [row.compliance for row in rows],
                "mbar": [row.compliance_avg for row in rows],
                "p": [row.compliance_probability for row in rows],
                "e": [row.error for row in rows],
                "now": self._clock_us(),
            },
        )
        return TickResult(period_id, k, {row[0]: row[1] for row in found}, maneuver_id)

    def close_period(self, period_id: str) -> Settlement:
        now_us = self._clock_us()
        rows = self._call(
            _CLOSE, {"period": period_id, "now": now_us, "max": postings.MAX_COUNTER_TOKENS}
        )
        return _settlement(period_id, rows)

    def expire_period(self, period_id: str) -> Settlement:
        now_us = self._clock_us()
        rows = self._call(
            _EXPIRE, {"period": period_id, "now": now_us, "max": postings.MAX_COUNTER_TOKENS}
        )
        return _settlement(period_id, rows)

    def expire_due(self, limit: int) -> ExpiredRecord:
        now_us = self._clock_us()
        rows = self._call(
            _EXPIRE_DUE, {"now": now_us, "limit": limit, "max": postings.MAX_COUNTER_TOKENS}
        )
        return ExpiredRecord(
            [r[1] for r in rows if r[0] == "period"], [r[1] for r in rows if r[0] == "pending"]
        )

    def seal(self, max_rows: int) -> BlockRecord | None:
        rows = self._call(_SEAL, {"now": self._clock_us(), "max_rows": max_rows})
        if not rows:
            return None
        return BlockRecord(
            **{name: rows[0]._mapping[name] for name in BlockRecord.__dataclass_fields__}
        )

    def _call(self, sql: str, params: dict[str, Any], conn: Connection | None = None) -> list[Any]:
        """One statement on an autocommit connection, retried on transient failures
        (``transactions.writing``), or, with ``conn``, in that connection's transaction (its
        writer retries it whole); a ledger function's own refusal is its domain error."""

        def once() -> list[Row]:
            try:
                if conn is not None:
                    result = conn.exec_driver_sql(sql, params)
                    return [Row(list(result.keys()), values) for values in result.fetchall()]
                return self._execute(sql, params)
            except DBAPIError as exc:
                translated = _translate(exc)
                if translated is not None:
                    raise translated from None
                raise

        return once() if conn is not None else transactions.writing(once)

    def _execute(self, sql: str, params: dict[str, Any]) -> list[Row]:
        """The statement on the pool's driver connection, in autocommit mode
        (``db.direct``: SQLAlchemy's Connection costs as much client time as the whole
        call takes on the server)."""
        names, rows = direct.execute(self.engine, sql, params)
        return [Row(names, values) for values in rows]


class Row:
    """A result row read by column name, as ``row.name`` or ``row._mapping[name]``."""

    __slots__ = ("_mapping",)

    def __init__(self, names: list[str], values: Sequence[Any]) -> None:
        self._mapping = dict(zip(names, values, strict=True))

    def __getattr__(self, name: str) -> Any:
        try:
            return self._mapping[name]
        except KeyError:
            raise AttributeError(name) from None

    def __getitem__(self, index: int) -> Any:
        return list(self._mapping.values())[index]


def ticks_params(
    items: dict[str, list[AssessmentRow]], k: int, cost: float, maneuver: str, now_us: int
) -> dict[str, Any]:
    """``_TICKS``'s parameters: one entry per driver, with the period it is in."""
    rows = [(period_id, row) for period_id, group in items.items() for row in group]
    return {
        "l_maneuver": maneuver,
        "l_k": k,
        "l_cost": cost,
        "l_periods": [period_id for period_id, _ in rows],
        "l_vehicles": [row.vehicle_id for _, row in rows],
        "l_c": [row.individual_cost for _, row in rows],
        "l_m": [row.compliance for _, row in rows],
        "l_mbar": [row.compliance_avg for _, row in rows],
        "l_p": [row.compliance_probability for _, row in rows],
        "l_e": [row.error for _, row in rows],
        "l_now": now_us,
    }


def ticks_result(rows: Sequence[Any], k: int, maneuver: str) -> dict[str, TickResult | None]:
    """What ``ledger_record_ticks`` returned, by period (None: a period that took none)."""
    found: dict[str, TickResult | None] = {}
    for row in rows:
        if row.vehicle_id is None:
            found[row.period_id] = None
            continue
        result = found.get(row.period_id)
        if result is None:
            result = found[row.period_id] = TickResult(row.period_id, k, {}, maneuver)
        result.charges_tokens[row.vehicle_id] = row.charge_tokens
    return found


def _arrays(items: Sequence[TransferOrder], now_us: int) -> dict[str, Any]:
    return {
        "ids": [item.id for item in items],
        "kinds": [item.kind for item in items],
        "debits": [item.debit_code for item in items],
        "credits": [item.credit_code for item in items],
        "amounts": [item.amount_tokens for item in items],
        "pendings": [item.pending_id for item in items],
        "timeouts": [timeout_us(item) for item in items],
        "now": now_us,
        "max": postings.MAX_COUNTER_TOKENS,
    }


def _translate(exc: DBAPIError) -> StoreError | None:
    """The domain error a ledger function raised, or None for any other failure."""
    orig = exc.orig
    if getattr(orig, "sqlstate", None) != "P0001":
        return None
    diag = getattr(orig, "diag", None)
    return _domain_error(
        getattr(diag, "message_hint", None),
        getattr(diag, "message_primary", None) or str(orig),
        getattr(diag, "message_detail", None),
    )


def _domain_error(name: str | None, message: str, detail_text: str | None) -> StoreError | None:
    """The ``ledger.errors`` exception of ledger_fail's HINT, MESSAGE and DETAIL."""
    cls = _ERRORS.get(name or "")
    if cls is None:
        return None
    detail = dict(part.split("=", 1) for part in (detail_text or "").split(";") if "=" in part)
    field = detail.get("field") or None
    error = cls(message, field=field) if cls is errors.IdempotencyConflict else cls(message)
    index = detail.get("index")
    if index:
        error.batch_index = int(index)  # type: ignore[attr-defined]
    return error


def _transfer_read(row: Any) -> TransferRecord:
    mapping = row._mapping
    return TransferRecord(**{name: mapping[name] for name in TransferRecord.__dataclass_fields__})


def _period_read(period_id: str, rows: list[Any]) -> PeriodRecord:
    assert rows, period_id
    first = rows[0]
    return PeriodRecord(
        id=period_id,
        status=first.status,
        opened_at_us=first.opened_at_us,
        expires_at_us=first.expires_at_us,
        resolved_at_us=first.resolved_at_us,
        last_k=first.last_k,
        redistribute=first.redistribute,
        tolls=tuple(
            TollRecord(
                r.vehicle_id, r.is_human, r.toll_tokens, r.charged_tokens, r.pending_transfer_id
            )
            for r in rows
        ),
    )


def _settlement(period_id: str, rows: list[Any]) -> Settlement:
    """As ``ledger.queries.settlement``, from ``ledger_settlement_rows``."""
    assert rows, period_id  # one row even for a period without any committed toll
    status = rows[0].status
    rows = [r for r in rows if r.vehicle_id is not None]
    expired = status == "expired"
    charged = {r.vehicle_id: 0 if expired else r.charged_tokens for r in rows}
    refunded = {r.vehicle_id: r.toll_tokens - (0 if expired else r.charged_tokens) for r in rows}
    if status == "open":
        refunded = {}
    shares = {r.vehicle_id: r.share_tokens for r in rows if r.share_tokens is not None}
    return Settlement(period_id, status, charged, refunded, shares)
