"""The wall ticks of one instant through the SP in one process: N maneuvers due at each
t_k, ticked each on its own (``tick_on_clock``, one after the other) or as one batch
(``instant``: one read, each planned, one save), with nothing else running.

    python bench/instant.py [--database-url postgresql|sqlite|URL] [--maneuvers 1,4,8]
        [--ticks 20] --json FILE

Per N, two SPs alike on two fresh databases (N copies of the paper's road 5 km apart: C,
U and B, B charged at every tick) tick the same instants in turn, one each way; per
instant it counts the statements sent (through SQLAlchemy and ``db.direct``) and times
the instant: wall time and this process's CPU time, per maneuver's tick. It reports the
medians, and checks both ledgers (``verify`` clean). On a tree without the batch (before
it) only ``each`` runs: the same file measures both trees side by side (run it with each
tree's interpreter from a copy in that tree).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, event

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from tick_unit import fresh_database  # noqa: E402

from app.settings import Settings  # noqa: E402
from app.sp import SocialPlanner  # noqa: E402
from db import direct  # noqa: E402
from db.engine import make_engine  # noqa: E402
from db.schema import upgrade_to_head  # noqa: E402
from ledger.service import Ledger  # noqa: E402
from registry import Registry, StateReport, Station  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from wire.clock import ITS_EPOCH_UNIX_S  # noqa: E402

DELTA_S = 0.1
START_S = 700_000_000.0
"""t_0 on the road's clock (on the Delta grid)."""

_statements = [0]
_real_execute = direct.execute


def _counted(engine: Engine, sql: str, params: Any) -> Any:
    _statements[0] += 1
    return _real_execute(engine, sql, params)


direct.execute = _counted  # type: ignore[assignment]


class World:
    """One SP on a fresh database, its clock on the road's, N wall maneuvers started."""

    def __init__(self, url: str, count: int) -> None:
        upgrade_to_head(url)
        self.engine = make_engine(url)
        event.listen(self.engine, "before_cursor_execute", lambda *_: self._statement())
        self.now = ITS_EPOCH_UNIX_S + START_S
        clock: Callable[[], float] = lambda: self.now  # noqa: E731
        settings = Settings(
            environment="test",
            database_url=url,
            operator_token="operator-secret-for-the-bench-0123456789",
            auditor_token="auditor-secret-for-the-bench-01234567890",
            warm_up_on_start=False,
        )
        ledger = Ledger(self.engine, clock=clock)
        ledger.setup()
        registry = Registry(self.engine, clock)
        scenario = load_scenario(settings.scenario_path)
        self.sp = SocialPlanner(ledger, registry, scenario, settings, clock)
        self.roads = [str(n) for n in range(count)]
        for road in self.roads:
            for name, kind, speed in (
                ("C", "CAV", 30.0),
                ("U", "obstacle", None),
                ("B", "HDV", 28.0),
            ):
                station = Station(f"{name}{road}", kind, desired_speed_mps=speed)
                self.sp.credentials.register(station, 3600.0)
            self.sp.accounts.top_up(f"B{road}", 10_000, transfer_id=f"t-B{road}")
            self.sp.accounts.open_period(f"p{road}", {f"B{road}": 20}, cav_id=f"C{road}")
        self.report(0)
        for road in self.roads:
            self.sp.maneuvers.request(f"C{road}", f"m{road}", f"U{road}", f"p{road}", clock="wall")

    def _statement(self) -> None:
        _statements[0] += 1

    def report(self, k: int) -> float:
        """t_k, the clock there and every vehicle reporting at it."""
        t = START_S + k * DELTA_S
        self.now = ITS_EPOCH_UNIX_S + t
        dt, reports = k * DELTA_S, []
        for n, road in enumerate(self.roads):
            x = 5000.0 * n
            reports += [
                StateReport(f"B{road}", t, x - 50.0 + 28.0 * dt, 4.0, 0.0, 28.0),
                StateReport(f"C{road}", t, x + 25.0 * dt, 0.0, 0.0, 25.0),
                StateReport(f"U{road}", t, x + 40.0 + 25.0 * dt, 0.0, 0.0, 25.0),
            ]
        self.sp.registry.reports.record(reports)
        return t

    def tick(self, k: int, batch: bool) -> dict[str, float]:
        """The instant t_k (each maneuver on its own, or as one batch), timed."""
        t = self.report(k)
        ids = [f"m{road}" for road in self.roads]
        before, w0, c0 = _statements[0], time.perf_counter(), time.process_time()
        if batch:
            instant = self.sp.maneuvers.instant(t, ids, time.perf_counter())
            for entry in instant.planning():
                instant.plan(entry)
            outcomes = list(instant.close().values())
        else:
            outcomes = [self.sp.maneuvers.tick_on_clock(m, t, time.perf_counter()) for m in ids]
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        failed = [o for o in outcomes if isinstance(o, Exception)]
        assert not failed, failed
        return {
            "wall_ms_per_tick": 1000 * wall / len(ids),
            "cpu_ms_per_tick": 1000 * cpu / len(ids),
            "statements_per_instant": _statements[0] - before,
        }


def level(kind: str, count: int, ticks: int, folder: Path) -> dict[str, Any]:
    """N maneuvers ticked both ways, the two ways in turn at every instant."""
    ways = ["each", "batch"]
    worlds, drops = {}, []
    batched = True
    for way in ways:
        url, drop = fresh_database(kind, folder, f"{way}-{count}")
        drops.append(drop)
        worlds[way] = World(url, count)
        batched = batched and hasattr(worlds[way].sp.maneuvers, "instant")
    if not batched:
        ways = ["each"]
    found: dict[str, list[dict[str, float]]] = {way: [] for way in ways}
    try:
        for k in range(1, ticks + 1):
            for way in ways if k % 2 else reversed(ways):
                found[way].append(worlds[way].tick(k, way == "batch"))
        row: dict[str, Any] = {"maneuvers": count, "instants": ticks}
        for way in ways:
            for name in ("wall_ms_per_tick", "cpu_ms_per_tick", "statements_per_instant"):
                row[f"{way}_{name}_p50"] = round(statistics.median(f[name] for f in found[way]), 3)
            row[f"{way}_ledger_verified"] = worlds[way].sp.ledger.verify().clean
    finally:
        for world in worlds.values():
            world.engine.dispose()
        for drop in drops:
            drop()
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--database-url", default="postgresql")
    parser.add_argument("--maneuvers", default="1,4,8")
    parser.add_argument("--ticks", type=int, default=20)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for count in (int(n) for n in args.maneuvers.split(",")):
            row = level(args.database_url, count, args.ticks, Path(folder))
            rows.append(row)
            print(json.dumps(row), flush=True)
    result = {"database": args.database_url, "delta_s": DELTA_S, "levels": rows}
    args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
