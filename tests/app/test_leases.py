"""The leases of wall maneuvers: shares, takeover when a holder's session ends, handover
of a surplus between ticks, a holder that does not move deposed (one that ticks late is
not); on real PostgreSQL sessions too. And the push relay's notification stays small."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import pytest

from app.leases import AdvisoryLeases, Claimable, SoleLeases
from app.relay import NOTIFY_MAX_BYTES, Note
from db.replicas import LockSession
from registry import ManeuverRecord
from tests.databases import postgres_schema

DELTA = 0.1


@dataclass
class Server:
    """Advisory locks as PostgreSQL keeps them: (space, key) -> (holder pid, count)."""

    locks: dict[tuple[int, int], tuple[int, int]] = field(default_factory=dict)
    alive: set[int] = field(default_factory=set)
    pids: int = 100


class FakeSession:
    def __init__(self, server: Server) -> None:
        self.server, self.pid = server, 0

    def connect(self) -> str:
        if self.pid not in self.server.alive:
            self.server.pids += 1
            self.pid = self.server.pids
            self.server.alive.add(self.pid)
        return "public"

    def _check(self) -> None:
        if self.pid not in self.server.alive:
            raise ConnectionError("terminated")

    def locks(self, spaces: list[int]) -> list[tuple[int, int, int, bool]]:
        self._check()
        return [(s, k, p, p == self.pid) for (s, k), (p, _) in self.server.locks.items()]

    def try_lock(self, space: int, keys: list[int]) -> list[bool]:
        self._check()
        got = []
        for key in keys:
            holder, count = self.server.locks.get((space, key), (self.pid, 0))
            got.append(holder == self.pid)
            if holder == self.pid:
                self.server.locks[(space, key)] = (self.pid, count + 1)
        return got

    def unlock(self, space: int, keys: list[int]) -> None:
        self._check()
        for key in keys:
            holder, count = self.server.locks[(space, key)]
            assert holder == self.pid
            if count == 1:
                del self.server.locks[(space, key)]
            else:
                self.server.locks[(space, key)] = (holder, count - 1)

    def terminate(self, pid: int) -> None:
        self.server.alive.discard(pid)
        self.server.locks = {k: v for k, v in self.server.locks.items() if v[0] != pid}

    def close(self) -> None:
        self.terminate(self.pid)


def due(ids: list[str], late_s: float = 0.0, k: int = 1) -> list[Claimable]:
    return [Claimable(m, late_s, k) for m in ids]


def replica(
    server: Server, name: str, depose_after_s: float = 2.0, clock: list[float] | None = None
) -> AdvisoryLeases:
    """A replica on the fake server; with ``clock``, its monotonic clock reads ``clock[0]``."""
    local = time.time if clock is None else (lambda: clock[0])
    leases = AdvisoryLeases(FakeSession(server), name, DELTA, depose_after_s, local)
    leases.claim([], [])  # present: counted among the replicas
    return leases


IDS = [f"m{i}" for i in range(6)]


def test_replicas_share_the_maneuvers_and_take_a_dead_ones_over() -> None:
    server = Server()
    a, b, c = (replica(server, n) for n in "abc")
    mine = [r.claim(due(IDS), IDS) for r in (a, b, c)]
    assert [len(m) for m in mine] == [2, 2, 2]  # a share each: 6 over 3
    assert set().union(*mine) == set(IDS) and sum(map(len, mine)) == len(IDS)
    a.session.close()  # a dies: its session and its locks go
    again = [r.claim(due(IDS), IDS) for r in (b, c)]
    assert set().union(*again) == set(IDS) and sum(map(len, again)) == len(IDS)
    assert a.claim(due(IDS), IDS) == set()  # a's calls fail: it drops what it had
    assert a.sessions_lost == 1 and a.held() == frozenset()


def test_an_overdue_maneuver_is_taken_past_the_share_and_ended_ones_given_back() -> None:
    server = Server()
    a, b = replica(server, "a"), replica(server, "b")
    assert len(a.claim(due(IDS[:4]), IDS[:4])) == 2
    overdue = due(IDS[:4], late_s=2 * DELTA)
    assert len(a.claim(overdue, IDS[:4])) == 4  # nobody else took them in a whole Delta
    assert b.claim(due(IDS[:4]), IDS[:4]) == set()
    a.claim([], IDS[:1])  # three of them ended
    assert a.held() == frozenset(IDS[:1])
    assert len(server.locks) == 3  # its own and the two presence locks


def test_a_surplus_is_handed_over_after_its_tick() -> None:
    server = Server()
    a = replica(server, "a")
    assert a.claim(due(IDS), IDS) == set(IDS)  # alone: all six
    b = replica(server, "b")
    assert b.claim(due(IDS), IDS) == set()  # all held
    assert a.claim(due(IDS), IDS) == set(IDS)  # a still ticks them this time ...
    handed = [m for m in IDS if not a.after_tick(m)]  # ... and hands two over after
    assert len(handed) == 2  # 6 over 2 is 3 each; one over the share is kept
    assert b.claim(due(IDS), IDS) == set(handed)


def test_a_holder_that_does_not_move_is_deposed_one_that_ticks_late_is_not() -> None:
    server, now = Server(), [0.0]
    a = replica(server, "a", depose_after_s=0.05, clock=now)
    b = replica(server, "b", depose_after_s=0.05, clock=now)
    assert a.claim(due(IDS[:2], 2 * DELTA), IDS[:2]) == set(IDS[:2])  # overdue: both
    late = 1.0  # a whole second late, but its next k moves on every time b looks
    for k in range(1, 4):
        b.claim(due(IDS[:2], late, k), IDS[:2])
        now[0] += 0.06
    assert b.depositions == 0 and a.held() == frozenset(IDS[:2])
    b.claim(due(IDS[:2], late, 3), IDS[:2])  # stuck at k = 3 for longer than 0.05 s
    assert b.depositions == 1
    assert a.claim(due(IDS[:2]), IDS[:2]) == set()  # a learns it lost its session
    assert b.claim(due(IDS[:2], late, 3), IDS[:2]) == set(IDS[:2])


def test_one_process_on_its_own_ticks_everything() -> None:
    sole = SoleLeases()
    assert sole.claim(due(IDS), IDS) == set(IDS) and sole.after_tick("m0")
    sole.claim([], IDS[:2])
    assert sole.held() == frozenset(IDS[:2])


def test_leases_on_postgresql_sessions() -> None:
    with postgres_schema() as url:
        a = AdvisoryLeases(LockSession(url), "a", DELTA, 2.0)
        b = AdvisoryLeases(LockSession(url), "b", DELTA, 2.0)
        try:
            a.claim([], IDS)
            b.claim([], IDS)
            first = a.claim(due(IDS), IDS), b.claim(due(IDS), IDS)
            assert a.replicas == 2 and b.replicas == 2
            assert first[0] | first[1] == set(IDS) and not first[0] & first[1]
            a.close()  # the session ends: PostgreSQL drops its locks as its backend exits
            taken: set[str] = set()
            for _ in range(50):  # the clock claims once per Delta
                taken = b.claim(due(IDS, late_s=2 * DELTA), IDS)
                if taken == set(IDS):
                    break
                time.sleep(DELTA / 5)
            assert taken == set(IDS) and b.replicas == 1
        finally:
            a.close()
            b.close()


@pytest.mark.parametrize("participants", [7, 300])
def test_a_notification_names_the_tick_within_the_payload_limit(participants: int) -> None:
    ids = ["C", "U", *(f"vehicle-{i:04d}-on-a-long-road-name" for i in range(participants))]
    maneuver = ManeuverRecord("m1", "C", "U", "p1", ids, "longitudinal", 3, 3, {}, {})
    text = Note.of("replica-0", maneuver, 2, None, 1.0).payload()
    assert len(text.encode()) <= NOTIFY_MAX_BYTES
    assert json.loads(text)["m"] == "m1"  # one letter a field on the channel
    note = Note.parse(text)
    assert note is not None and (note.maneuver_id, note.k, note.ended) == ("m1", 2, None)
    assert note.participants == (ids if participants == 7 else None)  # too many: read instead


@pytest.mark.parametrize(
    "payload", ["not json", "[1, 2]", '{"o": "replica-1", "m": "m1"}', '{"o": 1, "k": "two"}']
)
def test_a_notification_that_is_not_one_is_refused_alone(payload: str) -> None:
    assert Note.parse(payload) is None
