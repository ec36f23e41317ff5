"""The live view at scale: 300 vehicles on the road, drawn in headless Chromium.

The SP runs in this process (uvicorn in a thread, SQLite) with its live stream as it is:
the vehicles' reports are stored each Delta through the registry (``registry.reports``,
as the report writer stores them), and a synthetic tick feed of 10 maneuvers of 10
participants each (references, assessments, a pair) is handed to the push hub from a
worker thread each Delta, as the SP's tick threads hand theirs. The page (``/live``,
signed in with the auditor's token) draws it all; the bench reads from the page the
frames it painted each second and, for every tick, when it was painted.

    .venv/bin/python bench/live.py [--quick] --json FILE

``fps``: the median of the per-second paint counts; ``tick_to_paint_ms_p99``: from the
moment a tick is handed to the hub to the end of the paint that first shows it (the
page's ``performance.timeOrigin + now()``, the same machine's wall clock);
``receive_to_paint_ms_p99``: the page's own share (from the frame's arrival).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

# Run as `python bench/live.py`, this file's folder comes first on sys.path, and its
# ledger.py and planner.py would shadow the project's packages: the repository's root
# instead (for tests.browser, the headless Chromium the browser tests use).
ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [str(ROOT)] + [
    p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent
]

import uvicorn  # noqa: E402

from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from db.schema import upgrade_to_head  # noqa: E402
from planner.record import (  # noqa: E402
    AgentAssessment,
    AssessmentRecord,
    CostsRecord,
    PairRecord,
    Phase,
    TickRecord,
    TrajectoryRecord,
)
from registry import ManeuverRecord, StateReport  # noqa: E402
from registry.vehicles.service import Station  # noqa: E402
from tests.browser import chromium, until  # noqa: E402
from wire.clock import road_time_s  # noqa: E402

VEHICLES = 300
MANEUVERS = 10
PARTICIPANTS = 10
DELTA_S = 0.1
AUDITOR = "auditor-token-for-the-live-bench-0123456789"
OPERATOR = "operator-token-for-the-live-bench-012345678"


def _place(i: int) -> tuple[str, str, float, float, float]:
    """Vehicle i: (id, kind, x at t = 0, lane y, speed)."""
    kind = "CAV" if i % 4 == 0 else "obstacle" if i % 29 == 0 else "HDV"
    return f"v{i:03d}", kind, 10.0 * i, 4.0 * (i % 2), 25.0 + (i % 7)


def _record(k: int, time_s: float, members: list[str]) -> TickRecord:
    humans = members[2:]
    refs = {
        v: TrajectoryRecord(time_s, DELTA_S, 10.0 * n, 26.0, [0.1] * 30)
        for n, v in enumerate(members)
    }
    agents = {
        v: AgentAssessment(0.9, 0.8 + 0.01 * (k % 10), 0.7, 0.3, 0.2 * (k % 5)) for v in humans
    }
    costs = CostsRecord(0.1 * (k % 10), {v: 0.2 for v in humans})
    return TickRecord(
        k,
        time_s,
        Phase.LONGITUDINAL,
        PairRecord(humans[0], humans[1], (1, 2)),
        {v: n + 1 for n, v in enumerate(humans)},
        costs,
        AssessmentRecord(0.5, agents),
        refs,
        k % 10 == 0,
        lateral_go=k > 30,
    )


class Feed:
    """The road's reports and the synthetic ticks, each Delta, from a worker thread."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.placed = [_place(i) for i in range(VEHICLES)]
        self.handed: dict[tuple[str, int], float] = {}
        self.stop = threading.Event()
        self.t0 = road_time_s()
        self.rounds_s: list[float] = []
        """How long each Delta's reports and ticks took to hand over."""

    def register(self) -> None:
        registry = self.app.state.planner.registry
        for vid, kind, *_ in self.placed:
            registry.vehicles.register(Station(vid, kind, proclivity=0.5), vid * 2, 2**62)

    def run(self) -> None:
        registry, hub = self.app.state.planner.registry, self.app.state.hub
        groups = [
            [self.placed[(m * 29 + n) % VEHICLES][0] for n in range(PARTICIPANTS)]
            for m in range(MANEUVERS)
        ]
        k = 0
        while not self.stop.is_set():
            now = road_time_s()
            t = now - self.t0
            reports = [
                StateReport(vid, now, x + v * t, y, 0.0, v) for vid, _, x, y, v in self.placed
            ]
            registry.reports.record(reports)
            for m, members in enumerate(groups):
                maneuver = ManeuverRecord(
                    f"m{m}",
                    members[0],
                    members[1],
                    None,
                    members,
                    "longitudinal",
                    k + 1,
                    k,
                    {},
                    {},
                )
                self.handed[(f"m{m}", k)] = time.time()
                hub.ticked(maneuver, _record(k, now, members), None)
            k += 1
            self.rounds_s.append(road_time_s() - now)
            self.stop.wait(max(0.0, DELTA_S - (road_time_s() - now)))


def _serve(app: Any) -> tuple[uvicorn.Server, threading.Thread, str]:
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        thread.join(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    return server, thread, f"http://127.0.0.1:{port}"


def measure(seconds: float) -> dict[str, Any]:
    folder = Path(tempfile.mkdtemp(prefix="live-bench-"))
    url = f"sqlite:///{folder / 'sp.sqlite3'}"
    upgrade_to_head(url)
    settings = Settings(
        environment="test",
        database_url=url,
        operator_token=OPERATOR,
        auditor_token=AUDITOR,
        warm_up_on_start=False,
    )
    app = create_app(settings)
    server, thread, base = _serve(app)
    feed = Feed(app)
    feed.register()
    feeding = threading.Thread(target=feed.run, daemon=True)
    try:
        with chromium() as browser:
            browser.get(f"{base}/live")
            browser.find_element("id", "token").send_keys(AUDITOR)
            browser.find_element("css selector", "#signin-form button").click()
            feeding.start()
            until(browser, f"return window.liveView.drawn().length >= {VEHICLES}", 60)
            browser.find_element("tag name", "body").send_keys("0")  # the whole road
            samples = _sample(browser, seconds)
            painted = browser.execute_script("return window.liveView.stats.painted")
            on_page = browser.execute_script("return window.liveView.stats.delays_ms")
            drawn = len(browser.execute_script("return window.liveView.drawn()"))
    finally:
        feed.stop.set()
        server.should_exit = True
        thread.join(10)
    delays = [
        p["painted_epoch_ms"] - 1000 * feed.handed[(p["maneuver_id"], p["k"])]
        for p in painted
        if (p["maneuver_id"], p["k"]) in feed.handed
    ]
    result = _result(drawn, samples, delays, seconds)
    result["receive_to_paint_ms_p99"] = round(_p99(sorted(on_page)) or 0.0, 1)
    result["load_average_1m"] = round(os.getloadavg()[0], 2)
    result["ticks_handed"] = len(feed.handed)
    # writing 300 reports and handing 10 ticks to the hub, each Delta: past 100 ms the feed
    # runs slower than 10 Hz (the machine's cores are then the limit, not the page)
    result["feed_round_ms_median"] = round(1000 * statistics.median(feed.rounds_s), 1)
    return result


def _p99(ordered: list[float]) -> float | None:
    return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)] if ordered else None


def _sample(browser: Any, seconds: float) -> list[int]:
    samples = []
    for _ in range(math.ceil(seconds)):
        before = browser.execute_script("return window.liveView.stats.total")
        time.sleep(1.0)  # a bench measures a rate over wall time
        samples.append(browser.execute_script("return window.liveView.stats.total") - before)
    return samples


def _result(drawn: int, samples: list[int], delays: list[float], seconds: float) -> dict[str, Any]:
    delays.sort()
    p99 = _p99(delays)
    return {
        "vehicles": drawn,
        "fps": statistics.median(samples) if samples else 0,
        "fps_samples": samples,
        "tick_to_paint_ms_p99": None if p99 is None else round(p99, 1),
        "tick_to_paint_ms_median": round(statistics.median(delays), 1) if delays else None,
        "ticks_painted": len(delays),
        "seconds": seconds,
        "maneuvers": MANEUVERS,
        "browser": "headless Chromium (Debian), software rendering, 1280x720",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 s of painting, not 20")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    result = measure(5.0 if args.quick else 20.0)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
