"""The SP's tick time with the IPOPT reference and with the fast solvers, side by side.

    python bench/planner.py [--quick] --json FILE

Runs, in one process and with both solvers: the paper scenario's closed loop, random
closed loops (M = 1..10, any CAV/HDV mix), single ticks with M = 2, 5, 10, 20 candidate
vehicles, and 1, 10, 100 independent maneuvers ticked together. Prints median and p99 per
OCP kind and per whole SP tick (LaneChangeProcess.tick: the SP's work, not the world's
human responses), the speedup reference/fast, and whether every decision agreed (merging
pair, every feasibility verdict, costs to 1e-3, t^l). C's lateral OCP (eq. 21) is also
solved three ways side by side (IPOPT expanded, IPOPT on the MX graph, the fast solver):
``lateral_fast_speedup`` (expanded median / fast median), ``lateral_fast_ms_median``; the
tick at t^l gets its own figures (``lateral_start_tick_ms``, ``tick_ms_p99_ratio_lateral``:
the fast p99 with it over ``tick_ms_p99_without_lateral_start``). The machine is shared:
compare the columns of one run, and quote medians.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

# Run as `python bench/planner.py`, this file's folder comes first on the import path and
# its name would shadow the planner package: drop that one entry (nothing else changes).
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

from planner.lateral import LateralOcp  # noqa: E402
from planner.lateral_fast import FastLateralOcp, same_move  # noqa: E402
from planner.merging import MergePlanner
from planner.options import PlanVehicle, TickPlan
from planner.problems import LateralSolver  # noqa: E402
from planner.record import TickRecord  # noqa: E402
from planner.vehicles import VehicleKind  # noqa: E402
from sim.closed_loop import build_process, build_world, run_closed_loop  # noqa: E402
from sim.results import RunResult  # noqa: E402
from sim.scenario import Scenario, load_scenario, random_scenario  # noqa: E402

SOLVERS = ("ipopt", "fast")
COST_RTOL = 1e-3


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def stats_ms(values_s: list[float]) -> dict[str, float]:
    ms = [1000.0 * v for v in values_s]
    return {
        "median": percentile(ms, 50),
        "p99": percentile(ms, 99),
        "max": max(ms, default=math.nan),
        "count": len(ms),
    }


def _close(a: float, b: float) -> bool:
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= COST_RTOL * max(1.0, abs(a), abs(b))


def same_plan(a: TickPlan, b: TickPlan) -> bool:
    if a.cav.feasible != b.cav.feasible or not _close(a.cav.cost, b.cav.cost):
        return False
    if len(a.options) != len(b.options):
        return False
    for x, y in zip(a.options, b.options, strict=True):
        if (x.front_id, x.rear_id, x.feasible) != (y.front_id, y.rear_id, y.feasible):
            return False
        if not _close(x.cost, y.cost):
            return False
    pair_a = None if a.chosen is None else (a.chosen.front_id, a.chosen.rear_id)
    pair_b = None if b.chosen is None else (b.chosen.front_id, b.chosen.rear_id)
    return pair_a == pair_b


Planned = list[tuple[TickRecord, TickPlan | None]]
"""A run's tick records, each with the full plan of its tick."""


def planned_run(scenario: Scenario) -> tuple[RunResult, Planned]:
    ticks: Planned = []
    run = run_closed_loop(scenario, on_tick=lambda process, r: ticks.append((r, process.last_plan)))
    return run, ticks


def same_run(a: RunResult, b: RunResult, ticks_a: Planned, ticks_b: Planned) -> bool:
    if (a.feasible, a.t_lateral_s, a.last.pair) != (b.feasible, b.t_lateral_s, b.last.pair):
        return False
    if len(ticks_a) != len(ticks_b):
        return False
    for (x, plan_x), (y, plan_y) in zip(ticks_a, ticks_b, strict=True):
        if x.phase != y.phase or x.pair != y.pair:
            return False
        if (plan_x is None) != (plan_y is None):
            return False
        if plan_x is not None and plan_y is not None and not same_plan(plan_x, plan_y):
            return False
    return True


def kind_times(result: RunResult, into: dict[str, list[float]]) -> None:
    for kind, values in result.solve_times_ms().items():
        into[kind].extend(v / 1000.0 for v in values)


def closed_loops(
    scenarios: list[Scenario], repeats: dict[str, int]
) -> tuple[dict[str, list[float]], dict[str, dict[str, list[float]]], bool, list[dict[str, Any]]]:
    """Tick times and per-kind solve times of every scenario with both solvers (the ticks
    also under "planning_<solver>" without and "lateral_start_<solver>" with lateral_go:
    the tick at t^l, which solves eq. 21)."""
    ticks: dict[str, list[float]] = {s: [] for s in SOLVERS}
    planning: dict[str, list[float]] = {s: [] for s in SOLVERS}
    starts: dict[str, list[float]] = {s: [] for s in SOLVERS}
    before: dict[str, list[float]] = {s: [] for s in SOLVERS}
    kinds: dict[str, dict[str, list[float]]] = {s: defaultdict(list) for s in SOLVERS}
    identical = True
    rows = []
    for scenario in scenarios:
        runs: dict[str, tuple[RunResult, Planned]] = {}
        for solver in SOLVERS:
            for _ in range(repeats[solver]):
                run, planned = planned_run(scenario.with_solver(solver))
                ticks[solver].extend(run.tick_times_s)
                for k, (t, r) in enumerate(zip(run.tick_times_s, run.records, strict=True)):
                    (starts if r.lateral_go else planning)[solver].append(t)
                    if r.lateral_go and k > 0:
                        before[solver].append(run.tick_times_s[k - 1])
                kind_times(run, kinds[solver])
                runs[solver] = (run, planned)
        agree = same_run(runs["ipopt"][0], runs["fast"][0], runs["ipopt"][1], runs["fast"][1])
        identical &= agree
        rows.append(
            {
                "scenario": scenario.meta.name,
                "identical": agree,
                "merging_pair": runs["fast"][0].summary()["merging_pair"],
                "feasible": runs["fast"][0].feasible,
                "t_lateral_s": runs["fast"][0].t_lateral_s,
            }
        )
    for solver in SOLVERS:
        ticks["planning_" + solver] = planning[solver]
        ticks["lateral_start_" + solver] = starts[solver]
        ticks["before_lateral_start_" + solver] = before[solver]
    return ticks, kinds, identical, rows


def plan_vehicles(scenario: Scenario) -> tuple[PlanVehicle, PlanVehicle, list[PlanVehicle]]:
    def pv(vid: str) -> PlanVehicle:
        v = scenario.vehicle(vid)
        return PlanVehicle(v.id, VehicleKind(v.kind), v.x_m, v.speed_mps, v.desired)

    return pv(scenario.merging.id), pv(scenario.obstacle.id), [pv(v.id) for v in scenario.fast_lane]


def scaling_in_m(
    paper: Scenario, sizes: tuple[int, ...], repeats: dict[str, int]
) -> dict[str, Any]:
    """One SP tick (MergePlanner.plan at t_0) with M candidates, median over seeds."""
    out: dict[str, Any] = {}
    for m in sizes:
        times: dict[str, list[float]] = {s: [] for s in SOLVERS}
        identical = True
        for seed in range(3):
            scenario = random_scenario(500 + seed, m, 0.5, paper)
            cav, obstacle, lane = plan_vehicles(scenario)
            plans = {}
            for solver in SOLVERS:
                planner = MergePlanner(scenario.with_solver(solver).planner_params())
                for _ in range(repeats[solver]):
                    started = time.perf_counter()
                    plans[solver] = planner.plan(0.0, 0.0, cav, obstacle, lane)
                    times[solver].append(time.perf_counter() - started)
            identical &= same_plan(plans["ipopt"], plans["fast"])
            assert len(plans["fast"].candidates) == m
        out[str(m)] = {
            "tick_ms_median": {s: stats_ms(times[s])["median"] for s in SOLVERS},
            "identical": identical,
        }
    return out


def scaling_in_maneuvers(
    paper: Scenario, counts: tuple[int, ...], rounds: int, ipopt_max: int
) -> dict[str, Any]:
    """K independent maneuvers ticked one after the other each sampling period in one
    process: SP time per round, and per maneuver tick. Every maneuver plays the same random
    M = 5 scenario, so the work per maneuver is the same at every K and only K changes
    (with different scenarios a round's time would depend on which of them happen to solve
    their lateral OCP in the rounds measured)."""
    out: dict[str, Any] = {}
    for count in counts:
        entry: dict[str, Any] = {}
        for solver in SOLVERS:
            if solver == "ipopt" and count > ipopt_max:
                continue
            scenario = random_scenario(900, 5, 0.5, paper).with_solver(solver)
            loops = [(build_process(scenario), build_world(scenario)) for _ in range(count)]
            delta = paper.maneuver.sampling_period_s
            per_round = []
            for k in range(rounds):
                started = time.perf_counter()
                reports = [process.tick(k * delta, world.states()) for process, world in loops]
                per_round.append(time.perf_counter() - started)
                for (_, world), record in zip(loops, reports, strict=True):
                    if not record.phase.ended:
                        world.advance(record, delta)
            median_ms = 1000.0 * statistics.median(per_round)
            entry[solver] = {"round_ms_median": median_ms, "per_maneuver_ms": median_ms / count}
        out[str(count)] = entry
    return out


def lateral_solvers(paper: Scenario, rounds: int) -> dict[str, Any]:
    """Eq. 21 (C's lateral OCP) as the SP builds it, three ways side by side, alternating:
    IPOPT on the problem expanded to scalar expressions (the reference), IPOPT on the same
    problem left as an MX graph, and the fast solver; at C's speeds from 15 to 35 m/s with
    and without the lateral-acceleration bound. Whether the verdicts agree and the moves
    are the same to the fast solver's stated tolerance (planner.lateral_fast.same_move)."""
    params = paper.maneuver_params()
    limits, wheelbase, lane = params.planner.limits, paper.road.wheelbase_m, paper.road.lane_width_m
    solvers: dict[str, LateralSolver] = {
        "expanded": LateralOcp(limits, wheelbase, lane, expand=True),
        "graph": LateralOcp(limits, wheelbase, lane, expand=False),
        "fast": FastLateralOcp(limits, wheelbase, lane),
    }
    times: dict[str, list[float]] = {name: [] for name in solvers}
    graph_agrees = moves_agree = True
    for k in range(rounds):
        speed = 15.0 + 20.0 * k / max(1, rounds - 1)
        accel = params.lateral_accel_max_mps2 if k % 2 == 0 else None
        results = {
            name: ocp.solve(
                0.0,
                100.0,
                speed,
                params.alpha_phi,
                params.planner.alpha_t,
                lateral_accel_max_mps2=accel,
            )
            for name, ocp in solvers.items()
        }
        for name, result in results.items():
            times[name].append(result.solve_time_s)
        ref, graph, fast = results["expanded"], results["graph"], results["fast"]
        graph_agrees &= _close(ref.cost, graph.cost)
        moves_agree &= ref.feasible == fast.feasible and (
            ref.trajectory is None
            or (fast.trajectory is not None and same_move(ref.trajectory, fast.trajectory))
        )
    stats = {name: stats_ms(values) for name, values in times.items()}
    return {
        "solve_ms": stats,
        "speedup": stats["graph"]["median"] / stats["expanded"]["median"],
        "fast_speedup": stats["expanded"]["median"] / stats["fast"]["median"],
        "optima_agree": graph_agrees,
        "moves_agree": moves_agree,
    }


def print_table(title: str, rows: list[tuple[str, ...]]) -> None:
    print(f"\n{title}")
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  " + "  ".join(cell.rjust(w) for cell, w in zip(r, widths, strict=True)))


FRESH_PROCESS = """
import json, sys
from sim.closed_loop import run_closed_loop
from sim.scenario import load_scenario
run = run_closed_loop(load_scenario().with_solver("fast"))
print(json.dumps([
    [k, 1000 * t, r.solve_ms.get("lateral", [])]
    for k, (t, r) in enumerate(zip(run.tick_times_s, run.records)) if r.lateral_go or k == 0
]))
"""


def fresh_processes(count: int) -> dict[str, Any]:
    """The paper's closed loop on the fast path in ``count`` new interpreters, one after
    another: the first tick (k = 0, which loads the longitudinal kernels) and the tick at
    t^l with its lateral solve, each the first of its kind in its process."""
    first, start, solve = [], [], []
    for _ in range(count):
        out = subprocess.run(
            [sys.executable, "-c", FRESH_PROCESS], check=True, capture_output=True, text=True
        )
        rows = json.loads(out.stdout)
        first.append(rows[0][1])
        start.append(rows[-1][1])
        solve.extend(rows[-1][2])
    return {
        "first_tick_ms": first,
        "lateral_start_tick_ms": start,
        "lateral_solve_ms": solve,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer scenarios (< 1 min)")
    parser.add_argument("--json", type=Path, required=True, help="write the results here")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    paper = load_scenario()
    quick = args.quick
    repeats = {"ipopt": 1, "fast": 3 if quick else 10}

    for solver in SOLVERS:  # warm-up: build the solvers, load the compiled kernels
        run_closed_loop(paper.with_solver(solver))
    ticks, kinds, paper_identical, _ = closed_loops([paper], repeats)
    randoms = [
        random_scenario(seed, 1 + seed % 10, (seed % 5) / 4.0, paper)
        for seed in range(6 if quick else 30)
    ]
    r_ticks, r_kinds, random_identical, rows = closed_loops(randoms, {"ipopt": 1, "fast": 1})
    m_sizes = (2, 5, 10, 20)
    by_m = scaling_in_m(paper, m_sizes, {"ipopt": 1, "fast": 5 if quick else 20})
    by_k = scaling_in_maneuvers(paper, (1, 10, 100), 5 if quick else 20, 10 if quick else 10)
    lateral = lateral_solvers(paper, 10 if quick else 40)
    fresh = fresh_processes(3 if quick else 5)

    tick = {s: stats_ms(ticks[s]) for s in SOLVERS}
    speedup = tick["ipopt"]["median"] / tick["fast"]["median"]
    identical = (
        paper_identical
        and random_identical
        and all(v["identical"] for v in by_m.values())
        and lateral["optima_agree"]
        and lateral["moves_agree"]
    )
    per_kind = {s: {k: stats_ms(v) for k, v in sorted(kinds[s].items())} for s in SOLVERS}
    result = {
        "tick_ms_median": {"reference": tick["ipopt"]["median"], "fast": tick["fast"]["median"]},
        "tick_ms_p99": {"reference": tick["ipopt"]["p99"], "fast": tick["fast"]["p99"]},
        "tick_speedup": speedup,
        "tick_ms_p99_without_lateral_start": {
            "reference": stats_ms(ticks["planning_ipopt"])["p99"],
            "fast": stats_ms(ticks["planning_fast"])["p99"],
        },
        "fast_tick_ms_without_lateral_start": stats_ms(ticks["planning_fast"]),
        "tick_ms_p99_ratio_lateral": tick["fast"]["p99"] / stats_ms(ticks["planning_fast"])["p99"],
        "lateral_start_tick_ms": {
            "reference": stats_ms(ticks["lateral_start_ipopt"]),
            "fast": stats_ms(ticks["lateral_start_fast"]),
            "fast_tick_before": stats_ms(ticks["before_lateral_start_fast"]),
            "fast_in_a_fresh_process": fresh,
        },
        "lateral_fast_speedup": lateral["fast_speedup"],
        "lateral_fast_ms_median": lateral["solve_ms"]["fast"]["median"],
        "decisions_identical": identical,
        "scenarios_checked": 1 + len(randoms) + 3 * len(m_sizes),
        "paper_identical": paper_identical,
        "random_closed_loops": rows,
        "random_tick_ms": {s: stats_ms(r_ticks[s]) for s in SOLVERS},
        "solve_ms_per_kind": {
            "reference": per_kind["ipopt"],
            "fast": per_kind["fast"],
            "random_reference": {k: stats_ms(v) for k, v in sorted(r_kinds["ipopt"].items())},
            "random_fast": {k: stats_ms(v) for k, v in sorted(r_kinds["fast"].items())},
        },
        "tick_ms_by_candidates": by_m,
        "tick_ms_by_maneuvers": by_k,
        "lateral_solve": lateral,
        "quick": quick,
        "bench_s": time.perf_counter() - started,
    }
    report(result)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0 if identical else 1


def report(result: dict[str, Any]) -> None:
    med, p99 = result["tick_ms_median"], result["tick_ms_p99"]
    print_table(
        "SP tick on the paper scenario (ms)",
        [
            ("solver", "median", "p99"),
            ("ipopt", f"{med['reference']:.3f}", f"{p99['reference']:.3f}"),
            ("fast", f"{med['fast']:.3f}", f"{p99['fast']:.3f}"),
            ("speedup", f"{result['tick_speedup']:.1f}x", ""),
        ],
    )
    q, s = result["tick_ms_p99_without_lateral_start"], result["lateral_start_tick_ms"]
    without = result["fast_tick_ms_without_lateral_start"]
    print(
        f"  p99 without the tick that solves the lateral OCP (eq. 21): "
        f"ipopt {q['reference']:.3f} ms, fast {q['fast']:.3f} ms "
        f"(fast p99 with it / without: {result['tick_ms_p99_ratio_lateral']:.2f}x)"
    )
    print(
        f"  the tick at t^l (median of {s['fast']['count']}): ipopt "
        f"{s['reference']['median']:.3f} ms, fast {s['fast']['median']:.3f} ms "
        f"(max {s['fast']['max']:.3f}; the other fast ticks: median {without['median']:.3f}, "
        f"p99 {q['fast']:.3f}, max {without['max']:.3f}; the tick before it: median "
        f"{s['fast_tick_before']['median']:.3f})"
    )
    fresh = s["fast_in_a_fresh_process"]
    print(
        f"  in {len(fresh['first_tick_ms'])} fresh processes, ms: the tick at t^l "
        f"{', '.join(f'{v:.2f}' for v in fresh['lateral_start_tick_ms'])} (its solve "
        f"{', '.join(f'{v:.3f}' for v in fresh['lateral_solve_ms'])}); the first tick "
        f"{', '.join(f'{v:.1f}' for v in fresh['first_tick_ms'])}"
    )
    kinds = result["solve_ms_per_kind"]
    rows = [("OCP kind", "ipopt median", "ipopt p99", "fast median", "fast p99")]
    for kind in sorted(set(kinds["reference"]) | set(kinds["random_reference"])):
        ref = kinds["reference"].get(kind) or kinds["random_reference"][kind]
        fast = kinds["fast"].get(kind) or kinds["random_fast"][kind]
        rows.append(
            (
                kind,
                f"{ref['median']:.3f}",
                f"{ref['p99']:.3f}",
                f"{fast['median']:.3f}",
                f"{fast['p99']:.3f}",
            )
        )
    print_table("Solve time per OCP kind, paper run (ms)", rows)
    rt = result["random_tick_ms"]
    print(
        f"\nrandom closed loops: tick median {rt['ipopt']['median']:.2f} ms (ipopt), "
        f"{rt['fast']['median']:.3f} ms (fast)"
    )
    rows = [("M", "ipopt ms", "fast ms", "identical")]
    for m, v in result["tick_ms_by_candidates"].items():
        t = v["tick_ms_median"]
        rows.append((m, f"{t['ipopt']:.2f}", f"{t['fast']:.3f}", str(v["identical"])))
    print_table("One SP tick by number of candidates M (median ms)", rows)
    rows = [("maneuvers", "ipopt ms/round", "fast ms/round", "fast ms/maneuver")]
    for k, v in result["tick_ms_by_maneuvers"].items():
        ipopt = v.get("ipopt", {}).get("round_ms_median")
        rows.append(
            (
                k,
                "-" if ipopt is None else f"{ipopt:.1f}",
                f"{v['fast']['round_ms_median']:.2f}",
                f"{v['fast']['per_maneuver_ms']:.3f}",
            )
        )
    print_table("Concurrent maneuvers, one tick each per round (median)", rows)
    lateral = result["lateral_solve"]
    solve = lateral["solve_ms"]
    print(
        f"\nlateral OCP (eq. 21), median: IPOPT expanded {solve['expanded']['median']:.2f} ms, "
        f"as an MX graph {solve['graph']['median']:.2f} ms ({lateral['speedup']:.1f}x), fast "
        f"{solve['fast']['median']:.4f} ms (p99 {solve['fast']['p99']:.4f}; "
        f"{lateral['fast_speedup']:.0f}x the expanded); IPOPT's optima agree: "
        f"{lateral['optima_agree']}, the fast moves are IPOPT's: {lateral['moves_agree']}"
    )
    print(
        f"\ndecisions identical: {result['decisions_identical']} "
        f"({result['scenarios_checked']} scenarios); {result['bench_s']:.0f} s"
    )


if __name__ == "__main__":
    sys.exit(main())
