"""A tick's cost through the SP in one process: what a stepped tick sends to the database
and how long it takes, with nothing else running in the service.

    python bench/tick_unit.py [--database-url postgresql|sqlite|URL] [--ticks 20]
        [--rounds 5] --json FILE

Each round opens a period for C holding B's toll and runs one stepped maneuver on the
paper's road (C behind U, B in the fast lane: B measured and charged at every tick) for
``--ticks`` ticks at most (to its end), the three vehicles' reports recorded before each
tick (not timed).
Per tick it counts the statements sent (through SQLAlchemy and ``db.direct``) and the
commits, and times the tick call: wall time and this process's CPU time. It reports the
medians per round and over all rounds, and checks the ledger (``verify`` clean, debits
equal credits). It uses only what ``main`` before the one unit of work had too, so the same
file measures both trees side by side (run it with each tree's interpreter from a copy in
that tree).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.settings import Settings  # noqa: E402
from app.sp import SocialPlanner  # noqa: E402
from db import direct  # noqa: E402
from db.engine import make_engine  # noqa: E402
from db.schema import upgrade_to_head  # noqa: E402
from ledger.service import Ledger  # noqa: E402
from registry import Registry, StateReport, Station  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402

POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
DELTA_S = 0.1


class Counts:
    """Statements sent and commits made on one engine."""

    def __init__(self, engine: Engine) -> None:
        self.statements = self.commits = 0
        event.listen(engine, "before_cursor_execute", lambda *_: self._statement())
        event.listen(engine, "commit", lambda *_: self._commit())
        real = direct.execute

        def execute(engine: Engine, sql: str, params: Any) -> Any:
            self.statements += 1
            self.commits += 1  # autocommit: the statement commits
            return real(engine, sql, params)

        direct.execute = execute  # type: ignore[assignment]

    def _statement(self) -> None:
        self.statements += 1

    def _commit(self) -> None:
        self.commits += 1


def _planner(engine: Engine, url: str) -> SocialPlanner:
    settings = Settings(
        environment="test",
        database_url=url,
        operator_token="operator-secret-for-the-bench-0123456789",
        auditor_token="auditor-secret-for-the-bench-01234567890",
        warm_up_on_start=False,
    )
    ledger = Ledger(engine)
    ledger.setup()
    registry = Registry(engine)
    return SocialPlanner(ledger, registry, load_scenario(settings.scenario_path), settings)


def _round(sp: SocialPlanner, counts: Counts, index: int, ticks: int) -> dict[str, Any]:
    """One maneuver of ``ticks`` ticks (on a road of its own: its vehicles are new)."""
    c, u, b = (f"{name}{index}" for name in ("C", "U", "B"))
    for vehicle_id, kind, speed in ((c, "CAV", 30.0), (u, "obstacle", None), (b, "HDV", 28.0)):
        sp.credentials.register(Station(vehicle_id, kind, desired_speed_mps=speed), 3600.0)
    sp.accounts.top_up(b, 1_000, transfer_id=f"t-{b}")
    sp.accounts.open_period(f"p{index}", {b: 20}, cav_id=c)
    names = {"B": b, "C": c, "U": u}

    def road(t: float) -> None:
        reports = [
            StateReport(names["B"], t, -50.0 + 28.0 * t, 4.0, 0.0, 28.0),
            StateReport(names["C"], t, 25.0 * t, 0.0, 0.0, 25.0),
            StateReport(names["U"], t, 40.0 + 25.0 * t, 0.0, 0.0, 25.0),
        ]
        sp.registry.reports.record(reports)

    road(0.0)
    sp.maneuvers.request(c, f"m{index}", u, f"p{index}")
    wall, cpu, statements, commits = [], [], [], []
    for k in range(ticks):
        t = round(DELTA_S * k, 10)
        road(t)
        before = (counts.statements, counts.commits)
        w0, c0 = time.perf_counter(), time.process_time()
        record = sp.maneuvers.tick(c, f"m{index}", t)
        wall.append(1000 * (time.perf_counter() - w0))
        cpu.append(1000 * (time.process_time() - c0))
        statements.append(counts.statements - before[0])
        commits.append(counts.commits - before[1])
        if record.phase.ended:  # (C merged: the last tick)
            break
    charged = len(sp.ledger.period_assessments(f"p{index}", limit=1000).items)
    return {
        "tick_wall_ms_p50": round(statistics.median(wall), 3),
        "tick_cpu_ms_p50": round(statistics.median(cpu), 3),
        "statements_per_tick_p50": statistics.median(statements),
        "commits_per_tick_p50": statistics.median(commits),
        "ticks": len(wall),
        "ticks_assessed": charged,
    }


def fresh_database(kind: str, folder: Path, name: str = "tick") -> tuple[str, Callable[[], None]]:
    """The URL of a fresh database (``sqlite``: a file ``name`` in ``folder``;
    ``postgresql``: a schema of its own; else the URL given), and what drops it afterwards."""
    if kind == "sqlite":
        return f"sqlite:///{folder / f'{name}.sqlite3'}", lambda: None
    if kind != "postgresql":
        return kind, lambda: None
    schema = f"bench_{name.replace('-', '_')}_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))

    def drop() -> None:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()

    return f"{POSTGRES}?options=-csearch_path%3D{schema}", drop


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--database-url", default="postgresql")
    parser.add_argument("--ticks", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        url, drop = fresh_database(args.database_url, Path(folder))
        try:
            upgrade_to_head(url)
            engine = make_engine(url)
            sp = _planner(engine, url)
            counts = Counts(engine)
            rounds = [_round(sp, counts, i, args.ticks) for i in range(args.rounds)]
            totals = sp.ledger.totals()
            result = {
                "database": args.database_url,
                "ticks": args.ticks,
                "rounds": rounds,
                "tick_wall_ms_p50": statistics.median(r["tick_wall_ms_p50"] for r in rounds),
                "tick_cpu_ms_p50": statistics.median(r["tick_cpu_ms_p50"] for r in rounds),
                "statements_per_tick": statistics.median(
                    r["statements_per_tick_p50"] for r in rounds
                ),
                "commits_per_tick": statistics.median(r["commits_per_tick_p50"] for r in rounds),
                "ledger_verified": sp.ledger.verify().clean,
                "debits_equal_credits": totals["debits_posted_tokens"]
                == totals["credits_posted_tokens"],
            }
            engine.dispose()
        finally:
            drop()
    args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    print(
        f"{args.database_url}: tick wall p50 {result['tick_wall_ms_p50']} ms, cpu p50 "
        f"{result['tick_cpu_ms_p50']} ms, {result['statements_per_tick']} statements and "
        f"{result['commits_per_tick']} commits a tick, ledger "
        f"{'verified' if result['ledger_verified'] else 'NOT verified'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
