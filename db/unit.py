"""One unit of work across the stores on one engine.

A flow that changes two stores (a tick: the registry saves it, the ledger assesses it;
a period: the registry binds it to a CAV and its fleets, the ledger opens it) commits
once: the store that writes first carries the other's ``Part`` into its own write, so
both commit together or not at all, and a crash anywhere leaves the flow whole or absent.

A part runs in the carrying write's transaction (``run``, on its connection: SQLite, and
PostgreSQL where that write is several statements); on PostgreSQL it may also be one
set-returning function call (``call``) that the carrying write's single statement makes
on the row it wrote, so the flow stays one statement and one round trip.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from sqlalchemy import Connection
from sqlalchemy.exc import DBAPIError

R = TypeVar("R")


@dataclass(frozen=True)
class Call:
    """A part as one function call on PostgreSQL: ``sql`` is a set-returning call
    (``name({saved}, %(p_x)s, ...)``) with its own ``params`` (their names prefixed, so
    that they do not meet the carrying statement's); ``{saved}`` is the keys of the rows
    the carrying statement wrote (the maneuvers whose tick it saved), which it fills in:
    the call takes those rows' part only, and the statement makes it once for all of
    them. A parameter that is a list has one entry per row of the part, so that the calls
    of many writes join end to end (``joined_calls``); ``translate`` turns a failure the
    function raised into the store's own error (None: not one of its own)."""

    sql: str
    params: dict[str, Any]
    translate: Callable[[DBAPIError], Exception | None]


@dataclass(frozen=True)
class Rows:
    """A part as one data-modifying statement on PostgreSQL (``INSERT ... SELECT ... FROM
    unnest(%(r_x)b, ...)``, its ``params`` prefixed): the carrying statement runs it as one
    more of its ``WITH`` clauses, so the flow stays one statement; a key it violates fails
    the whole statement."""

    sql: str
    params: dict[str, Any]


@dataclass(frozen=True)
class Part(Generic[R]):
    """What another store's write carries: ``run`` inside its transaction (given its
    connection; None: the part alone, where its store writes without a transaction of its
    own: the ledger's autocommit calls on PostgreSQL); ``call`` the same as one function
    call of the carrying statement (PostgreSQL only, None where there is none)."""

    run: Callable[[Connection | None], R]
    call: Call | None = field(default=None)
    rows: Rows | None = field(default=None)
    """The same as one data-modifying statement (PostgreSQL only; None where there is
    none)."""


def joined_calls(calls: Sequence[Call]) -> Call:
    """Calls of one function made as one: their list parameters end to end (the others,
    such as the time now, the first call's)."""
    first = calls[0]
    assert all(call.sql == first.sql for call in calls), "calls of one function only"
    params = {
        name: [item for call in calls for item in call.params[name]]
        if isinstance(value, list)
        else value
        for name, value in first.params.items()
    }
    return Call(first.sql, params, first.translate)
