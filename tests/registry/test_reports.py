"""The registry's state reports: the latest per vehicle and the recent history the ticks
read, on SQLite and PostgreSQL."""

from __future__ import annotations

from dataclasses import astuple
from typing import Any

import pytest
from sqlalchemy import Engine, create_engine, event, func, insert, select

from registry import REPORT_HISTORY_S, ClockBounds, Outcome, Registry, StateReport
from registry.reports import around as reports_around
from registry.reports import service as reports_service
from registry.reports.around import Near
from registry.reports.models import REPORTS_FILLFACTOR, ReportHistoryRow, ReportRow
from registry.reports.records import Observation
from registry.vehicles.service import Station

STORED, STALE = Outcome.STORED, Outcome.STALE


def _row(report: StateReport) -> dict[str, Any]:
    return {
        "vehicle_id": report.vehicle_id,
        "generation_time_s": report.generation_time_s,
        "x_m": report.x_m,
        "y_m": report.y_m,
        "heading_rad": report.heading_rad,
        "speed_mps": report.speed_mps,
        "accel_mps2": report.accel_mps2,
    }


def _report(t: float, x: float = 0.0) -> StateReport:
    return StateReport("B", t, x, 4.0, 0.0, 25.0, 0.5)


def test_history_keeps_recent_reports_and_ignores_late_ones(engine: Engine) -> None:
    registry = Registry(engine)
    registry.vehicles.register(Station("B", "HDV"), "0" * 64, 2**62)
    times = [round(0.1 * n, 1) for n in range(0, 151)]  # 15 s at 10 Hz
    assert registry.reports.record([_report(t, 25.0 * t) for t in times[:50]]) == [STORED] * 50
    for t in times[50:]:
        assert registry.reports.record([_report(t, 25.0 * t)]) == [STORED]
    # late and duplicated reports change neither the latest nor the history
    assert registry.reports.record([_report(3.0, -1.0), _report(15.0, -1.0)]) == [STALE, STALE]
    assert registry.reports.latest(["B"])["B"] == _report(15.0, 375.0)
    kept = registry.reports.between(["B"], 0.0, 100.0)["B"]
    assert kept[-1] == _report(15.0, 375.0)
    assert [r.generation_time_s for r in kept] == sorted(r.generation_time_s for r in kept)
    # pruned about once a second: nothing older than the window plus that second
    assert 15.0 - REPORT_HISTORY_S - 1.0 <= kept[0].generation_time_s <= 15.0 - REPORT_HISTORY_S
    assert registry.reports.between(["B"], 4.95, 5.05)["B"] == [_report(5.0, 125.0)]
    assert registry.reports.between(["B", "nobody"], 20.0, 30.0) == {}
    with engine.connect() as conn:
        rows = conn.execute(select(func.count()).select_from(ReportHistoryRow)).scalar_one()
    assert rows == len(kept)


def test_observations_are_pruned_with_their_observers_history(engine: Engine) -> None:
    """Two observers' observations, each pruned to the window as their history is (on
    PostgreSQL one statement for all the vehicles of a batch)."""
    registry = Registry(engine)
    for vehicle_id in ("C", "D", "B"):
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id * 64, 2**62)
    seen = Observation("B", 10.0, 4.0, 25.0, 0.5, 0.2)
    for n in range(0, 151):  # 15 s at 10 Hz, both observers in every batch
        t = round(0.1 * n, 1)
        registry.reports.record(
            [StateReport(v, t, 25.0 * t, 0.0, 0.0, 25.0, 0.0, (seen,)) for v in ("C", "D")]
        )
    kept = registry.reports.observations_between(["B"], 0.0, 100.0)["B"]
    for observer in ("C", "D"):
        times = [o.generation_time_s for o in kept if o.observer_id == observer]
        assert 15.0 - REPORT_HISTORY_S - 1.0 <= min(times) <= 15.0 - REPORT_HISTORY_S
        assert max(times) == 15.0
    history = registry.reports.between(["C", "D"], 0.0, 100.0)
    assert {v: len(r) for v, r in history.items()} == {
        o: len([k for k in kept if k.observer_id == o]) for o in ("C", "D")
    }


def test_a_report_another_process_stored_meanwhile_is_no_error(engine: Engine) -> None:
    """Two SP processes can take the same report at once: the second finds its history row
    (or the newer latest row) written already, and the batch still goes through."""
    registry = Registry(engine)
    registry.vehicles.register(Station("B", "HDV"), "0" * 64, 2**62)
    registry.vehicles.register(Station("A", "HDV"), "1" * 64, 2**62)
    assert registry.reports.record([_report(1.0)]) == [STORED]
    with engine.begin() as conn:  # what the other process wrote between our read and write
        conn.execute(insert(ReportHistoryRow).values(**_row(_report(2.0))))
    other = StateReport("A", 2.0, 0.0, 4.0, 0.0, 25.0, 0.0)
    assert registry.reports.record([_report(2.0), other]) == [STORED, STORED]
    assert registry.reports.latest(["B", "A"]) == {"B": _report(2.0), "A": other}
    assert [r.generation_time_s for r in registry.reports.between(["B"], 0, 9)["B"]] == [1, 2]


def test_the_newer_first_report_wins_a_race_with_another_writer(
    engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Another process writes a vehicle's first row, older than ours, after we looked for
    it and before we write it: ours, the newer, is the latest all the same."""
    if engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock keeps the other writer out of that window")
    registry = Registry(engine)
    registry.vehicles.register(Station("D", "HDV"), "2" * 64, 2**62)
    real = reports_service._row
    raced: list[bool] = []

    def with_a_racing_writer(report: StateReport) -> tuple[Any, ...]:
        if not raced:
            raced.append(True)
            with engine.begin() as other:
                older = StateReport("D", 1.0, 0.0, 4.0, 0.0, 25.0, 0.0)
                other.execute(insert(ReportRow).values(**_row(older), received_at_us=0))
        return real(report)

    monkeypatch.setattr(reports_service, "_row", with_a_racing_writer)
    mine = StateReport("D", 2.0, 25.0, 4.0, 0.0, 25.0, 0.0)
    assert registry.reports.record([mine]) == [STORED]
    assert raced and registry.reports.latest(["D"])["D"] == mine


def test_a_report_far_ahead_of_the_vehicles_clock_is_implausible(engine: Engine) -> None:
    now = [1000.0]
    bounds = ClockBounds(rate_max=50.0, jump_max_s=10.0, first_window_s=30.0)
    registry = Registry(engine, clock=lambda: now[0], clock_bounds=bounds)
    for vid in ("B", "A"):
        registry.vehicles.register(Station(vid, "HDV"), vid * 64, 2**62)
    assert registry.reports.record([_report(1.0)]) == [STORED]
    far, near = _report(1e9), _report(5.0)
    assert registry.reports.record([far, near]) == [Outcome.IMPLAUSIBLE, STORED]
    now[0] += 2.0  # two seconds later the vehicle may be up to 100 s ahead
    assert registry.reports.record([_report(104.0), _report(106.0)]) == [STORED, STORED]
    # A's first report is bounded by the road's clock (B's newest, carried to now)
    first = StateReport("A", 500.0, 0.0, 4.0, 0.0, 25.0)
    assert registry.reports.record([first]) == [Outcome.IMPLAUSIBLE]
    assert registry.reports.record([StateReport("A", 130.0, 0.0, 4.0, 0.0, 25.0)]) == [STORED]


def test_only_the_reports_transaction_commits_without_waiting_for_the_disk(engine: Engine) -> None:
    """On PostgreSQL the reports commit with ``synchronous_commit = off`` for their own
    transaction only: the connection goes back to the pool committing synchronously, so the
    ledger's and the ticks' transactions on it stay durable at commit."""
    if engine.dialect.name != "postgresql":
        pytest.skip("SQLite commits the reports as it commits everything")
    single = create_engine(engine.url, pool_size=1, max_overflow=0)
    statements: list[str] = []
    event.listen(single, "before_cursor_execute", lambda *a: statements.append(a[2]))
    try:
        registry = Registry(single)
        registry.vehicles.register(Station("S", "HDV"), "5" * 64, 2**62)
        assert registry.reports.record([StateReport("S", 1.0, 0.0, 4.0, 0.0, 25.0)]) == [STORED]
        assert "SET LOCAL synchronous_commit = off" in statements
        with single.connect() as conn:  # the same connection, back from the pool
            assert conn.exec_driver_sql("SHOW synchronous_commit").scalar() == "on"
    finally:
        single.dispose()


def test_a_latest_report_is_replaced_in_place(engine: Engine) -> None:
    """On PostgreSQL replacing a vehicle's latest report is a HOT update (migration 0015: no
    replaced column indexed, room left on the page): no new index entry, nothing for vacuum.
    An index on ``received_at_us`` made every one of them a full update."""
    if engine.dialect.name != "postgresql":
        pytest.skip("HOT updates are PostgreSQL's")
    Registry(engine).vehicles.register(Station("B", "HDV"), "0" * 64, 2**62)
    statements = reports_service.pg_statements()
    count = "SELECT pg_stat_get_xact_tuples_{}('sp_reports'::regclass)"
    with engine.begin() as conn:  # the counts of this transaction, exact
        for k in range(1, 7):
            row = (*reports_service._row(_report(float(k), x=float(k))), 1000 * k, None)
            conn.exec_driver_sql(statements.latest, statements.parameters([row]))
        updated = conn.exec_driver_sql(count.format("updated")).scalar()
        hot = conn.exec_driver_sql(count.format("hot_updated")).scalar()
        fillfactor = conn.exec_driver_sql(
            "SELECT reloptions FROM pg_class WHERE oid = 'sp_reports'::regclass"
        ).scalar()
    assert (updated, hot) == (5, 5)
    assert fillfactor == [f"fillfactor={REPORTS_FILLFACTOR}"]


def test_a_ticks_read_takes_the_vehicles_near_c_and_u_with_their_history(engine: Engine) -> None:
    """``around``: the latest reports in [x_C - rear, x_U + front] and of the listed
    vehicles wherever they are, with their history and what was observed of them in the
    window; on PostgreSQL one statement, which must give what the three queries give."""
    registry = Registry(engine)
    road = {
        "C": 100.0,
        "U": 150.0,
        "in1": 60.0,
        "in2": 200.0,
        "far": 900.0,
        "back": -100.0,
        "listed": 5000.0,
    }
    for vehicle_id in road:
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id.ljust(64, "0"), 2**62)
    for n in range(0, 31):  # 3 s at 10 Hz
        t = round(0.1 * n, 1)
        seen = (Observation("in1", road["in1"] + 25 * t, 4.0, 25.0, 0.5, 0.2),)
        registry.reports.record(
            [
                StateReport(v, t, x + 25.0 * t, 0.0, 0.0, 25.0, 0.1, seen if v == "C" else ())
                for v, x in road.items()
            ]
        )
    # at t = 3: x_C = 175, x_U = 225: the window [175 - 120, 225 + 60] = [55, 285]
    found = registry.reports.around("C", "U", 120.0, 60.0, ["listed"], 2.45, 2.75)
    assert sorted(found.latest) == ["C", "U", "in1", "in2", "listed"]
    assert found.latest["in2"] == StateReport("in2", 3.0, 275.0, 0.0, 0.0, 25.0, 0.1)
    assert sorted(found.history) == ["C", "U", "in1", "in2", "listed"]
    assert [r.generation_time_s for r in found.history["in1"]] == [2.5, 2.6, 2.7]
    assert [r.x_m for r in found.history["in1"]] == [122.5, 125.0, 127.5]
    assert list(found.observations) == ["in1"]
    assert [(o.observer_id, o.generation_time_s) for o in found.observations["in1"]] == [
        ("C", 2.5),
        ("C", 2.6),
        ("C", 2.7),
    ]
    assert found.observations["in1"][0].observation == Observation(
        "in1", 122.5, 4.0, 25.0, 0.5, 0.2
    )
    # C without a report: no range to take, only U and the listed vehicles
    assert sorted(registry.reports.around("nobody", "U", 120.0, 60.0, [], 0.0, 9.0).latest) == ["U"]
    with engine.connect() as conn:
        for window in ((2.45, 2.75), (0.0, 9.0), (5.0, 6.0)):
            for cav, obstacle, also in (
                ("C", "U", ["listed"]),
                ("back", "far", []),
                ("nobody", "U", ["C"]),
            ):
                near = Near(cav, obstacle, 120.0, 60.0, also, *window)
                three = reports_around.read_around(conn, near)
                one = registry.reports.around(cav, obstacle, 120.0, 60.0, also, *window)
                assert one == three


def test_an_instants_ticks_are_read_together_each_as_alone(engine: Engine) -> None:
    """``around_many``: every tick's read in one (on PostgreSQL one statement), each the
    same as its own ``around``, in the order asked, overlaps and repeats included."""
    registry = Registry(engine)
    road = {"C1": 100.0, "U1": 150.0, "a": 60.0, "C2": 5000.0, "U2": 5050.0, "b": 5020.0}
    for vehicle_id in road:
        registry.vehicles.register(Station(vehicle_id, "CAV"), vehicle_id.ljust(64, "0"), 2**62)
    for n in range(0, 11):
        t = round(0.1 * n, 1)
        seen = (Observation("a", road["a"] + 25 * t, 4.0, 25.0, 0.5, 0.2),)
        registry.reports.record(
            [
                StateReport(v, t, x + 25.0 * t, 0.0, 0.0, 25.0, 0.1, seen if v == "C1" else ())
                for v, x in road.items()
            ]
        )
    queries = [
        Near("C1", "U1", 120.0, 60.0, ["b"], 0.45, 0.75),
        Near("C2", "U2", 10.0, 10.0, [], 0.0, 1.0),
        Near("C1", "U1", 120.0, 60.0, ["b"], 0.45, 0.75),
        Near("nobody", "U2", 120.0, 60.0, ["a"], 0.9, 1.0),
    ]
    statements = []
    event.listen(engine, "before_cursor_execute", lambda *a: statements.append(a[2]))
    together = registry.reports.around_many(queries)
    if engine.dialect.name == "postgresql":
        assert statements == []  # one statement on the driver's connection, not through these
    alone = [registry.reports.around(*astuple(q)) for q in queries]
    assert together == alone
    assert sorted(together[0].latest) == ["C1", "U1", "a", "b"]
    assert sorted(together[1].latest) == ["C2", "U2", "b"]
    assert [o.observer_id for o in together[0].observations["a"]] == ["C1"] * 3
    assert sorted(together[3].latest) == ["U2", "a"]
    assert registry.reports.around_many([]) == []
