"""A replica killed just after a wake-up's claim: the survivor looks again at the
maneuvers another replica held, a fraction of the period later, and ticks the dead one's
within the period instead of a whole Delta later; a live holder keeps its own. The
database and the replicas are ``tests.app.test_replica_time``'s fakes; time moves by hand."""

from __future__ import annotations

import asyncio
import math

from app.clock import LOOK_AGAIN_AT, WallClock
from app.leases import AdvisoryLeases, SoleLeases
from tests.app.test_leases import Server, due, replica
from tests.app.test_replica_time import DELTA, GRACE, Database, Replica, Wall, true


def test_a_look_again_takes_a_dead_holders_lock_and_leaves_a_live_ones() -> None:
    server = Server()
    a, b = replica(server, "a"), replica(server, "b")
    ids = ["m0", "m1", "m2", "m3"]
    assert len(a.claim(due(ids), ids)) == 2
    held_by_a = set(a.held())
    assert b.claim(due(ids), ids) == set(ids) - held_by_a
    assert b.watching()
    assert b.look_again() == set() and b.watching()  # a is alive: its locks stay its own
    a.session.close()  # a dies after b's claim
    assert b.look_again() == held_by_a and not b.watching()
    assert b.held() == frozenset(ids)
    assert SoleLeases().look_again() == set() and not SoleLeases().watching()


def cluster_of_two() -> tuple[Database, Replica, Replica, float]:
    """Replicas r0 (holds m0, ticked up to k = 1) and r1, at the wake-up for k = 2."""
    database = Database()
    start_s = math.floor(database.road_s() / DELTA) * DELTA + DELTA
    database.walls["m0"] = Wall(start_s, next_k=1)
    r0, r1 = (Replica(database, f"r{i}", true(database), lambda *a: None) for i in range(2))
    database.now += start_s + DELTA + GRACE - database.road_s()
    asyncio.run(r0.round())
    assert [s[:3] for s in database.starts] == [("r0", "m0", 1)]
    database.now += DELTA
    return database, r0, r1, start_s + 2 * DELTA + GRACE


async def looks_and_ticks(wall: WallClock, woke_s: float) -> None:
    """The wake-up's looks again, and the ticks they start, run to their end."""
    await wall._look_again(woke_s)  # noqa: SLF001 - the loop's step, in line
    await asyncio.gather(*wall._ticks)  # noqa: SLF001


def test_a_holder_killed_after_the_wake_up_is_taken_over_within_the_period() -> None:
    database, r0, r1, woke_s = cluster_of_two()
    assert r1.wall.due() == [] and r1.wall.leases.watching()  # k = 2 due, r0 holds it
    assert isinstance(r0.wall.leases, AdvisoryLeases)
    r0.wall.leases.session.close()  # r0 dies right after r1's claim, before its tick
    asyncio.run(looks_and_ticks(r1.wall, woke_s))
    took = [s for s in database.starts if s[0] == "r1"]
    assert [s[1:3] for s in took] == [("m0", 2)]
    stored_at = took[0][3]
    assert stored_at <= woke_s + LOOK_AGAIN_AT[-1] * DELTA + 1e-9
    assert stored_at < woke_s + DELTA  # before the next wake-up


def test_a_live_holder_keeps_its_maneuver_through_the_looks() -> None:
    database, r0, r1, woke_s = cluster_of_two()
    assert r1.wall.due() == []
    asyncio.run(looks_and_ticks(r1.wall, woke_s))
    assert all(s[0] == "r0" for s in database.starts)
    assert r1.wall.leases.held() == frozenset()
    assert database.road_s() < woke_s + DELTA  # the looks end before the next wake-up


def test_one_replica_never_looks_again() -> None:
    database = Database()
    sole = Replica(database, "r0", true(database), lambda *a: None)
    sole.wall.leases = SoleLeases()
    before = database.now
    asyncio.run(looks_and_ticks(sole.wall, sole.wall.now_s()))
    assert database.now == before  # no look, no wait
