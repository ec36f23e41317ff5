"""The maneuvers' store: a tick's save is version-checked and all or nothing, and on
PostgreSQL its one statement stores what the transaction of several does."""

from __future__ import annotations

import json
from typing import Any

import pytest
from sqlalchemy import Engine, event, select

from db import direct
from db.errors import ConflictingUpdate, NotFound
from ledger.schemas import AssessmentRow
from ledger.service import Ledger
from registry import Registry
from registry.maneuvers import saves as maneuvers_saves
from registry.maneuvers.models import ManeuverRow, ManeuverTickRow
from registry.maneuvers.records import ManeuverRecord, StoredTick, TickSave
from registry.vehicles.service import Station

VEHICLES = ("C", "U", "A", "B")


def _snapshot(k: int, phase: str = "planning") -> dict[str, Any]:
    return {"k": k, "phase": phase, "start_s": 10.0, "state": [k, 0.5 * k]}


def _tick(maneuver_id: str, k: int) -> StoredTick:
    record = json.dumps({"k": k, "pair": ["A"]})
    return StoredTick(maneuver_id, k, 10.0 + 0.1 * k, "planning", k == 2, record)


def _create(registry: Registry, maneuver_id: str, trips: dict[str, str] | None) -> ManeuverRecord:
    return registry.maneuvers.create(
        maneuver_id,
        "C",
        "U",
        None if trips else "p1",
        list(VEHICLES),
        _snapshot(0),
        {"delta": 0.1},
        clock="wall",
        trips=trips,
    )


def _rows(engine: Engine, maneuver_id: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    with engine.connect() as conn:
        row = conn.execute(select(ManeuverRow).where(ManeuverRow.maneuver_id == maneuver_id)).one()
        ticks = conn.execute(
            select(ManeuverTickRow)
            .where(ManeuverTickRow.maneuver_id == maneuver_id)
            .order_by(ManeuverTickRow.k)
        ).all()
    skip = {"maneuver_id", "created_at_us", "updated_at_us"}
    return (
        {k: v for k, v in row._mapping.items() if k not in skip},
        [{k: v for k, v in t._mapping.items() if k not in skip} for t in ticks],
    )


def _play(registry: Registry, maneuver: ManeuverRecord) -> ManeuverRecord:
    """Three ticks: one as is, one where B left S(t), one that ends the maneuver."""
    m = registry.maneuvers.save_tick(maneuver, _snapshot(1), _tick(maneuver.maneuver_id, 0))
    m = registry.maneuvers.save_tick(
        m, _snapshot(2), _tick(m.maneuver_id, 1), participants=["C", "U", "A"]
    )
    return registry.maneuvers.save_tick(
        m,
        _snapshot(3, "completed"),
        _tick(m.maneuver_id, 2),
        participants=["C", "U", "A"],
        trips={"A": "trip-a2"} if m.trips is not None else None,
    )


@pytest.mark.parametrize("trips", [None, {"A": "trip-a", "B": "trip-b"}])
def test_a_ticks_save_stores_what_the_transaction_stores(
    engine: Engine, monkeypatch: pytest.MonkeyPatch, trips: dict[str, str] | None
) -> None:
    registry = Registry(engine)
    for vehicle_id in VEHICLES:
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id * 64, 2**62)
    fast = _play(registry, _create(registry, "fast", trips))
    with monkeypatch.context() as patched:  # the statements of several round trips
        patched.setattr(maneuvers_saves, "is_sqlite", lambda _: True)
        slow = _play(registry, _create(registry, "slow", trips))
    assert _rows(engine, "fast") == _rows(engine, "slow")
    assert fast == registry.maneuvers.get("fast")
    assert slow == registry.maneuvers.get("slow")
    assert (fast.version, fast.next_k, fast.phase, fast.participants) == (
        3,
        3,
        "completed",
        ["C", "U", "A"],
    )
    assert fast.trips == (None if trips is None else {"A": "trip-a2", "B": "trip-b"})


def test_a_save_on_a_stale_version_or_a_stored_k_writes_nothing(engine: Engine) -> None:
    registry = Registry(engine)
    for vehicle_id in VEHICLES:
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id * 64, 2**62)
    created = _create(registry, "m1", None)
    moved = registry.maneuvers.save_tick(created, _snapshot(1), _tick("m1", 0))
    before = _rows(engine, "m1")
    with pytest.raises(ConflictingUpdate):  # another writer moved the version on
        registry.maneuvers.save_tick(created, _snapshot(1), _tick("m1", 1))
    with pytest.raises(ConflictingUpdate):  # k = 0 is stored: the update is undone too
        registry.maneuvers.save_tick(moved, _snapshot(2), _tick("m1", 0))
    assert _rows(engine, "m1") == before
    assert registry.maneuvers.get("m1") == moved


@pytest.mark.parametrize("path", ["one statement", "transaction"])
def test_a_ticks_save_carries_its_assessment_whole_or_not_at_all(
    engine: Engine, monkeypatch: pytest.MonkeyPatch, path: str
) -> None:
    """On either path of the save (PostgreSQL's one statement when nobody joined, the
    transaction otherwise and on SQLite) the tick and the ledger's part commit together:
    a part the ledger refuses leaves no tick, and a period closed meanwhile takes none."""
    if path == "transaction":
        monkeypatch.setattr(maneuvers_saves, "is_sqlite", lambda _: True)
    registry = Registry(engine)
    for vehicle_id in VEHICLES:
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id * 64, 2**62)
    ledger = Ledger(engine)
    ledger.setup()
    ledger.create_wallet("B")
    ledger.top_up("B", 100, transfer_id="t-B")
    ledger.open_period("p1", {"B": 20})

    def assessed(k: int, driver: str = "B") -> Any:
        row = AssessmentRow(driver, 0.3, 0.2, 0.4, 0.5, 1.0)
        return lambda saved: ledger.assessing(
            k, 0.5, {saved.period_id: [row]}, maneuver_id=saved.maneuver_id
        )

    def assessments() -> list[int]:
        return [a.k for a in ledger.period_assessments("p1").items]

    m = _create(registry, "m1", None)
    m = registry.maneuvers.save_tick(m, _snapshot(1), _tick("m1", 0), carrying=assessed(0))
    assert assessments() == [0] and registry.maneuvers.get("m1") == m
    with pytest.raises(NotFound):  # the ledger refuses a driver without a toll: no tick
        registry.maneuvers.save_tick(m, _snapshot(2), _tick("m1", 1), carrying=assessed(1, "X"))
    assert registry.maneuvers.get("m1") == m
    assert [t.k for t in registry.maneuvers.ticks("m1")] == [0] and assessments() == [0]
    ledger.close_period("p1")
    m = registry.maneuvers.save_tick(m, _snapshot(2), _tick("m1", 1), carrying=assessed(1))
    assert [t.k for t in registry.maneuvers.ticks("m1")] == [0, 1] and assessments() == [0]
    assert ledger.verify().clean


@pytest.mark.parametrize("path", ["one statement", "transaction"])
def test_an_instants_ticks_are_saved_in_one_write_each_whole_or_absent(
    engine: Engine, monkeypatch: pytest.MonkeyPatch, path: str
) -> None:
    """``save_ticks``: the ticks of many maneuvers and their assessments in one write (on
    PostgreSQL one statement, the assessments one call), each whole or absent: one whose
    maneuver moved on is left out alone, and one whose assessment the ledger refuses is
    the only one refused."""
    if path == "transaction":
        monkeypatch.setattr(maneuvers_saves, "is_sqlite", lambda _: True)
    registry = Registry(engine)
    for vehicle_id in VEHICLES:
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id * 64, 2**62)
    ledger = Ledger(engine)
    ledger.setup()
    ledger.create_wallet("B")
    ledger.top_up("B", 100, transfer_id="t-B")
    ledger.open_period("p1", {"B": 20})

    def save(m: ManeuverRecord, k: int, driver: str = "B") -> TickSave:
        row = AssessmentRow(driver, 0.3, 0.2, 0.4, 0.5, 1.0)

        def assessed(saved: ManeuverRecord) -> Any:
            return ledger.assessing(k, 0.5, {"p1": [row]}, maneuver_id=saved.maneuver_id)

        return TickSave(m, _snapshot(k + 1), _tick(m.maneuver_id, k), carrying=assessed)

    def assessed() -> list[tuple[str, int]]:
        return sorted((a.maneuver_id, a.k) for a in ledger.period_assessments("p1").items)

    m1, m2, m3 = (_create(registry, m, None) for m in ("m1", "m2", "m3"))
    moved = registry.maneuvers.save_tick(m2, _snapshot(1), _tick("m2", 0))  # elsewhere
    writes = _Writes(engine, monkeypatch)
    found = registry.maneuvers.save_ticks([save(m1, 0), save(m2, 0), save(m3, 0)])
    assert writes.count == 1  # one statement, or one transaction's commit
    assert isinstance(found[1], ConflictingUpdate)
    assert found[0] == registry.maneuvers.get("m1") and found[2] == registry.maneuvers.get("m3")
    assert registry.maneuvers.get("m2") == moved
    assert assessed() == [("m1", 0), ("m3", 0)]
    assert [t.k for t in registry.maneuvers.ticks("m2")] == [0]
    first, third = found[0], found[2]
    assert isinstance(first, ManeuverRecord) and isinstance(third, ManeuverRecord)
    again = registry.maneuvers.save_ticks([save(first, 1, driver="X"), save(third, 1)])
    assert isinstance(again[0], NotFound)  # the ledger refuses a driver without a toll
    assert again[1] == registry.maneuvers.get("m3")
    assert registry.maneuvers.get("m1") == first
    assert assessed() == [("m1", 0), ("m3", 0), ("m3", 1)]
    assert ledger.verify().clean


class _Writes:
    """The writes to the database: statements on the driver's connection (``db.direct``)
    and commits of transactions."""

    def __init__(self, engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
        self.count = 0
        real = direct.execute

        def execute(engine: Engine, sql: str, params: Any) -> Any:
            self.count += 1
            return real(engine, sql, params)

        monkeypatch.setattr(direct, "execute", execute)
        event.listen(engine, "commit", lambda *_: self._commit())

    def _commit(self) -> None:
        self.count += 1
