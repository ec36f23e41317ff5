"""Which replica ticks which wall maneuver: a lease per maneuver, held in PostgreSQL as a
session-level advisory lock on one connection of the replica's own.

Why an advisory lock and not a lease row with an expiry: a replica that dies (SIGKILL,
an out-of-memory kill, a crash) has its socket closed by its kernel, and PostgreSQL ends
its session and drops every lock it held once the kernel has torn the process down (its
memory goes before its sockets: 10-100 ms for a replica); the others take the maneuvers
over at their next wake-up, or at a look again between wake-ups (``look_again``: a due
maneuver another replica held at the claim), with no expiry to wait out and no write per tick
to renew anything (PostgreSQL's write rate is what limits the replicas: every write kept
off it is a tick it can store). A lease row must expire before it can be taken, so its
expiry bounds the takeover from below and, to take over within 3 Delta, it would have to
be renewed every Delta by every replica and lapse after about 2 Delta: a replica busy for
200 ms on two shared cores would lose its leases while alive.

What the lock alone does not see is a replica that hangs without dying (stopped, or cut
off on its side only): its session lives on. The lease session asks the server for short
TCP keep-alives and a user timeout (a peer gone from the network ends the session within
a few seconds), and a maneuver due whose next k has not moved for ``lease_depose_after_s``
while its lock is held is taken: the holder's lease session is ended
(``pg_terminate_backend``). A holder that runs late but ticks (overruns, followed at
once) keeps its leases: deposing it would only move the lateness elsewhere. The
lease is for liveness only. Safety does not rest on it: a tick is stored only over the
snapshot version it read (two tickers: one stores, the other replays it) and the ledger's
assessments are idempotent per (period, vehicle, k).

Shares: each replica takes at most its share of the wall maneuvers (their number over the
replicas alive, counted by a presence lock each holds) plus any that are a whole Delta
overdue, so new maneuvers spread over the replicas and a dead one's are split among the
rest; one that holds more than its share plus one (a replica came back) hands the surplus
over right after their next tick, so the one that takes them ticks the next t_k on time.
With SQLite (one process) there is nothing to share: ``SoleLeases`` ticks all.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from app.agreed_clock import AgreedClock

log = logging.getLogger("app")


def key32(text: str) -> int:
    """A non-negative 31-bit advisory lock key (a collision only makes one replica tick
    both maneuvers: the locks count their holder's takes)."""
    digest = hashlib.blake2b(text.encode(), digest_size=4).digest()
    return int.from_bytes(digest, "big") & 0x7FFF_FFFF


class LockSession(Protocol):
    """``db.replicas.LockSession``: advisory locks on a session of the replica's own
    (every call may raise ``ConnectionError``: the session and its locks are gone)."""

    def connect(self) -> str: ...

    def locks(self, spaces: list[int]) -> list[tuple[int, int, int, bool]]: ...

    def try_lock(self, space: int, keys: list[int]) -> list[bool]: ...

    def unlock(self, space: int, keys: list[int]) -> None: ...

    def clock_s(self) -> float: ...

    def terminate(self, pid: int) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Claimable:
    """A wall maneuver due now, as the leases see it."""

    maneuver_id: str
    late_s: float
    """How long past t_k plus the report grace it is."""
    k: int = 0
    """The k of its next tick (it moves on while its holder ticks it, however late)."""


class Leases(Protocol):
    replicas: int
    """The replicas alive, as last seen."""

    def claim(self, due: Sequence[Claimable], under_way: Sequence[str]) -> set[str]:
        """The maneuvers of ``due`` this replica ticks now (its leases, old and new);
        leases of maneuvers no longer ``under_way`` are given back."""
        ...

    def release(self, maneuver_id: str) -> None: ...

    def watching(self) -> bool:
        """Whether the last claim saw maneuvers due that another replica holds (a look
        again, ``look_again``, may find their holder gone)."""
        ...

    def look_again(self) -> set[str]:
        """Take those of the last claim's maneuvers held elsewhere whose lock is free now
        (their holder died just before the claim, or handed them over); the ones taken
        (the others are watched until the next claim)."""
        ...

    def after_tick(self, maneuver_id: str) -> bool:
        """Whether this replica still ticks the maneuver after its tick (a lease past the
        replica's share is handed over then, between ticks, for the next to be on time)."""
        ...

    def held(self) -> frozenset[str]: ...

    def refuse(self) -> None:
        """Give back every lease and stop counting among the replicas (this replica's
        clock cannot be trusted: ``app.agreed_clock``); the next claim takes part again."""
        ...

    def database_clock_s(self) -> float | None:
        """The database's clock now (Unix seconds), None when it cannot be read; None
        always with no database of others to agree with."""
        ...

    def close(self) -> None: ...


class SoleLeases:
    """One process on its own database (SQLite): every wall maneuver is its own."""

    replicas = 1

    def __init__(self) -> None:
        self._held: set[str] = set()

    def claim(self, due: Sequence[Claimable], under_way: Sequence[str]) -> set[str]:
        self._held = {*self._held.intersection(under_way), *(d.maneuver_id for d in due)}
        return {d.maneuver_id for d in due}

    def release(self, maneuver_id: str) -> None:
        self._held.discard(maneuver_id)

    def watching(self) -> bool:
        return False

    def look_again(self) -> set[str]:
        return set()

    def after_tick(self, maneuver_id: str) -> bool:
        return True

    def held(self) -> frozenset[str]:
        return frozenset(self._held)

    def refuse(self) -> None:
        self._held.clear()

    def database_clock_s(self) -> float | None:
        return None

    def close(self) -> None:
        self._held.clear()


class AdvisoryLeases:
    """Leases as advisory locks on this replica's lease session (thread-safe; every call
    is one or two round trips on that session)."""

    def __init__(
        self,
        session: LockSession,
        replica_id: str,
        delta_s: float,
        depose_after_s: float,
        local: Callable[[], float] = time.time,
        skew_bound_s: float = 0.1,
    ) -> None:
        self.session, self.replica_id = session, replica_id
        self.delta_s, self.depose_after_s = delta_s, depose_after_s
        self.agreed = AgreedClock(local, skew_bound_s, self.database_clock_s)
        """The database's clock read on the lease session from ``local`` (this replica's
        clock): how long a holder's next k has not moved is measured on it, and the SP's
        wall maneuvers start on it."""
        self.replicas = 1
        self.claims = 0
        self.depositions = 0
        self.sessions_lost = 0
        self._lock = threading.Lock()
        self._held: dict[str, int] = {}
        self._handing: set[str] = set()
        self._space = self._presence = 0
        self._present = False
        self._moved: dict[str, tuple[int, float]] = {}
        """Each due maneuver another replica holds: its next k, and when it was first seen."""
        self._watched: dict[str, int] = {}
        """The due maneuvers another replica held at the last claim, and their keys."""

    def _connect(self) -> None:
        if self._present:
            return
        schema = self.session.connect()
        # the locks are the database's: one space per schema (tests share a database)
        self._space, self._presence = key32(f"{schema}:lease"), key32(f"{schema}:replica")
        self.session.try_lock(self._presence, [key32(self.replica_id)])
        self._present = True

    def _lost(self, exc: Exception) -> None:
        """The session broke: its locks are gone (or go when the server notices)."""
        self.sessions_lost += 1
        log.warning("lease session lost (%d leases dropped): %s", len(self._held), exc)
        self._held.clear()
        self._handing.clear()
        self._watched.clear()
        self._present = False
        self.session.close()

    def claim(self, due: Sequence[Claimable], under_way: Sequence[str]) -> set[str]:
        with self._lock:
            try:
                return self._claim(due, set(under_way))
            except ConnectionError as exc:
                self._lost(exc)
                return set()

    def _claim(self, due: Sequence[Claimable], under_way: set[str]) -> set[str]:
        self._connect()
        gone = [m for m in self._held if m not in under_way]
        if gone:
            self._unlock(gone)
        others: dict[int, int] = {}
        replicas = set()
        for space, key, pid, mine in self.session.locks([self._space, self._presence]):
            if space == self._presence:
                replicas.add(pid)
            elif not mine:
                others[key] = pid
        self.replicas = max(1, len(replicas))
        candidates = sorted(
            (d for d in due if d.maneuver_id not in self._held), key=lambda d: -d.late_s
        )
        free = [d for d in candidates if key32(d.maneuver_id) not in others]
        self._watched = {
            d.maneuver_id: key32(d.maneuver_id)
            for d in candidates
            if key32(d.maneuver_id) in others
        }
        stuck = self._stuck(candidates, others)
        for pid in sorted(stuck):
            log.warning("ending lease session %d: its maneuvers are overdue", pid)
            self.session.terminate(pid)
            self.depositions += 1
        share = math.ceil(len(under_way) / self.replicas)
        room = max(0, share - len(self._held))
        surplus = len(self._held) - share - 1  # one over the share is no reason to move
        self._handing = set(sorted(self._held)[:surplus]) if surplus > 0 else set()
        overdue = [d for d in free if d.late_s > self.delta_s]
        take = [*overdue, *[d for d in free if d.late_s <= self.delta_s][:room]]
        if take:
            keys = [key32(d.maneuver_id) for d in take]
            got = self.session.try_lock(self._space, keys)
            for d, key, ok in zip(take, keys, got, strict=True):
                if ok:
                    self._held[d.maneuver_id] = key
                    self.claims += 1
        return {d.maneuver_id for d in due if d.maneuver_id in self._held}

    def watching(self) -> bool:
        with self._lock:
            return bool(self._watched)

    def look_again(self) -> set[str]:
        with self._lock:
            if not self._watched or not self._present:
                return set()
            try:
                got = self.session.try_lock(self._space, list(self._watched.values()))
            except ConnectionError as exc:
                self._lost(exc)
                return set()
            taken = {m for m, ok in zip(self._watched, got, strict=True) if ok}
            for m in taken:
                self._held[m] = self._watched.pop(m)
                self.claims += 1
            return taken

    def _stuck(self, candidates: list[Claimable], others: dict[int, int]) -> set[int]:
        """The holders of maneuvers due whose next k has not moved for
        ``depose_after_s`` (a holder that runs late but ticks is left alone)."""
        now = self.agreed.now()
        moved, stuck = {}, set()
        for d in candidates:
            pid = others.get(key32(d.maneuver_id))
            if pid is None:
                continue
            k, since = self._moved.get(d.maneuver_id, (d.k, now))
            if k != d.k:
                since = now
            moved[d.maneuver_id] = (d.k, since)
            if d.late_s > self.depose_after_s and now - since > self.depose_after_s:
                stuck.add(pid)
        self._moved = moved
        return stuck

    def _unlock(self, maneuvers: list[str]) -> None:
        keys = [self._held.pop(m) for m in maneuvers]
        self.session.unlock(self._space, keys)

    def release(self, maneuver_id: str) -> None:
        with self._lock:
            if maneuver_id not in self._held:
                return
            try:
                self._unlock([maneuver_id])
            except ConnectionError as exc:
                self._lost(exc)

    def after_tick(self, maneuver_id: str) -> bool:
        with self._lock:
            if maneuver_id not in self._handing:
                return maneuver_id in self._held
            self._handing.discard(maneuver_id)
        self.release(maneuver_id)
        return False

    def held(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._held)

    def refuse(self) -> None:
        with self._lock:
            if not self._present:
                return
            try:
                if self._held:
                    self._unlock(list(self._held))
                self.session.unlock(self._presence, [key32(self.replica_id)])
            except ConnectionError as exc:
                self._lost(exc)
                return
            self._handing.clear()
            self._present = False

    def database_clock_s(self) -> float | None:
        with self._lock:
            try:
                return self.session.clock_s()
            except ConnectionError as exc:
                self._lost(exc)
                return None

    def close(self) -> None:
        with self._lock:
            self._held.clear()
            self._handing.clear()
            self._present = False
            self.session.close()
