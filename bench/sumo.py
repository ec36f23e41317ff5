"""The SUMO co-simulation's speed: simulated seconds per wall second, and where the time goes.

    python bench/sumo.py [--quick] [--reports all|near_cavs|both]
                         [--transport relay|streams|both] [--no-traci] --json FILE

A long version of the shipped highway (sim_client/sumo/scenarios/highway.toml): the road
lengthened so that about 300 vehicles are on it at once (quick: a shorter road and run),
3,600 veh/h, the same shares and drivers. First SUMO alone (LC2013, no SP) through libsumo
and through TraCI, the same run: the cost of the API. Then the bridge against an embedded
SP (SQLite) through libsumo, every vehicle reporting each step (``reports = all``) and,
with ``both``, only the vehicles within reach of a CAV in the slow lane (``near_cavs``);
the reports sent in one request a step, as a roadside unit relays them (``--transport
relay``, the default), or each vehicle over its own stream (``streams``). Keys:
``vehicles_max``, ``sim_s_per_wall_s``, ``sp_tick_ms_p99`` (a tick's round trip as C sees
it), ``maneuvers``, ``collisions``, and ``where_the_time_goes`` (wall seconds: SUMO's
steps, the other libsumo/TraCI calls, the reports, the ticks over C's stream,
registrations, periods and requests over REST, the human drivers' eq. 19 in the bridge;
and the SP's planner time, from its
/metrics). The machine has 2 cores shared with the SP and other work: one run each.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

# Run as `python bench/sumo.py`, this file's folder comes first on the import path and its
# name would shadow the eclipse-sumo wheel's `sumo` package: drop that one entry.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

from sim_client.sumo.install import Api  # noqa: E402
from sim_client.sumo.run import ModeRun, RunMode, co_service, run_modes  # noqa: E402
from sim_client.sumo.scenario import CoScenario, load_co_scenario  # noqa: E402


def long_highway(quick: bool, reports: str, transport: str = "streams") -> CoScenario:
    co, _ = load_co_scenario("highway")
    length_m, duration_s = (3000.0, 60.0) if quick else (9000.0, 420.0)
    data = co.model_dump()
    data["road"].update(length_m=length_m, lane_drop_m=length_m - 200.0)
    data["sumo"].update(duration_s=duration_s)
    data["demand"].update(flow_veh_per_h=3600.0, end_s=duration_s)
    data["bridge"].update(reports=reports, transport=transport)
    return CoScenario.model_validate(data)


def planner_seconds(url: str) -> float:
    """The SP's OCP solve time so far (its /metrics)."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    return sum(
        float(v) for v in re.findall(r"^sp_ocp_solve_seconds_sum\{[^}]*\} (\S+)", text, re.M)
    )


def row(run: ModeRun, planner_s: float | None = None) -> dict[str, Any]:
    s, c = run.summary, run.clock
    ticks = c.tick_ms
    return {
        "vehicles_max": s["vehicles_max"],
        "sim_s": s["sim_s"],
        "wall_s": s["wall_s"],
        "sim_s_per_wall_s": s["sim_s_per_wall_s"],
        "sp_tick_ms_p50": round(float(np.percentile(ticks, 50)), 2) if ticks else None,
        "sp_tick_ms_p99": round(float(np.percentile(ticks, 99)), 2) if ticks else None,
        "ticks": len(ticks),
        "maneuvers": sum(s["maneuvers"].values()),
        "maneuvers_by_outcome": s["maneuvers"],
        "collisions": s["collisions"],
        "reports": s["reports"],
        "reports_refused": s["reports_refused"],
        "ledger_verified": s["ledger_verified"],
        "where_the_time_goes": {
            "sumo_step_s": round(c.sumo_s, 2),
            "traci_calls_s": round(c.traci_s, 2),
            "reports_s": round(c.reports_s, 2),
            "ticks_ws_s": round(c.ticks_s, 2),
            "rest_registrations_periods_requests_s": round(c.requests_s, 2),
            "human_drivers_eq19_s": round(c.drivers_s, 2),
            "sp_planner_s": None if planner_s is None else round(planner_s, 2),
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a shorter road and run")
    parser.add_argument("--reports", default="both", choices=["all", "near_cavs", "both"])
    parser.add_argument("--transport", default="relay", choices=["relay", "streams", "both"])
    parser.add_argument("--no-traci", action="store_true", help="SUMO alone through libsumo only")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    _, ccc = load_co_scenario("highway")
    results: dict[str, Any] = {"quick": args.quick}
    with tempfile.TemporaryDirectory(prefix="bench-sumo-") as tmp:
        folder = Path(tmp)
        alone = long_highway(args.quick, "all")
        for api in (Api.LIBSUMO,) if args.no_traci else (Api.LIBSUMO, Api.TRACI):
            (run,) = run_modes(
                alone, ccc, folder / api.value, [RunMode.LC2013], None, api, keep_trajectories=False
            )
            results[f"sumo_alone_{api.value}"] = row(run)
            print(api.value, json.dumps(results[f"sumo_alone_{api.value}"]), flush=True)
        if not args.no_traci:
            lib, tra = results["sumo_alone_libsumo"], results["sumo_alone_traci"]
            ratio = lib["sim_s_per_wall_s"] / tra["sim_s_per_wall_s"]
            results["libsumo_over_traci"] = round(ratio, 2)
        kinds = ["all", "near_cavs"] if args.reports == "both" else [args.reports]
        transports = ["relay", "streams"] if args.transport == "both" else [args.transport]
        names = []
        with co_service(ccc, folder, None, None) as service:
            for reports in kinds:
                for transport in transports:
                    name = f"sp_reports_{reports}" + ("_relay" if transport == "relay" else "")
                    names.append(name)
                    co = long_highway(args.quick, reports, transport)
                    before = planner_seconds(service.base_url)
                    started = time.perf_counter()
                    (run,) = run_modes(
                        co, ccc, folder / name, [RunMode.SP], service, keep_trajectories=False
                    )
                    planner = planner_seconds(service.base_url) - before
                    results[name] = row(run, planner)
                    results[name]["bench_wall_s"] = round(time.perf_counter() - started, 1)
                    print(name, json.dumps(results[name]), flush=True)
    headline = results[names[0]]
    for key in ("vehicles_max", "sim_s_per_wall_s", "sp_tick_ms_p99", "maneuvers", "collisions"):
        results[key] = headline[key]
    results["where_the_time_goes"] = headline["where_the_time_goes"]
    results["headline"] = names[0]
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
