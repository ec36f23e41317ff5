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

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from sqlalchemy import Connection
from sqlalchemy.exc import DBAPIError

R = TypeVar("R")


@dataclass(frozen=True)
class Call:
    """A part as one function call on PostgreSQL: ``sql`` is a set-returning call
    (``name(%(p_x)s, {k}, ...)``) with its own ``params`` (their names prefixed, so that
    they do not meet the carrying statement's); ``{k}`` is the key of the row the carrying
    statement wrote (a tick's k), which it fills in from that row: the call is then made
    once for the row written, and never when none was (a lateral call on it). ``translate``
    turns a failure the function raised into the store's own error (None: not one of its
    own)."""

    sql: str
    params: dict[str, Any]
    translate: Callable[[DBAPIError], Exception | None]


@dataclass(frozen=True)
class Part(Generic[R]):
    """What another store's write carries: ``run`` inside its transaction (given its
    connection; None: the part alone, where its store writes without a transaction of its
    own: the ledger's autocommit calls on PostgreSQL); ``call`` the same as one function
    call of the carrying statement (PostgreSQL only, None where there is none)."""

    run: Callable[[Connection | None], R]
    call: Call | None = field(default=None)
