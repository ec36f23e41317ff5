"""How the paper run's headline numbers depend on values the paper leaves open.

    python bench/sensitivity.py [--quick] --json FILE

Sweeps e_max (eq. 18) and T (eq. 13c) around the scenario's choices and prints, for each,
the final C and c_4, Mbar_4, and the feasibility of Table I's columns with and without
compliance control. Writes the same rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from planner.compliance import ControllerMode
from sim.closed_loop import run_closed_loop
from sim.scenario import PAPER_SCENARIO, Scenario, load_scenario


def with_values(base: Scenario, section: str, **values: float) -> Scenario:
    block = getattr(base, section).model_copy(update=values)
    return base.model_copy(update={section: block})


def row(scenario: Scenario, label: str, value: float, table: bool) -> dict[str, Any]:
    summary = run_closed_loop(scenario).summary()
    out: dict[str, Any] = {
        "parameter": label,
        "value": value,
        "C_final": summary["C_final"],
        "c4_final": summary["c_final"].get("4"),
        "Mbar4_final": summary["Mbar_final"].get("4"),
        "t_lateral_s": summary["t_lateral_s"],
    }
    if table:
        for mode, name in ((ControllerMode.BOTH, "ccc"), (ControllerMode.NONE, "baseline")):
            out[f"{name}_feasible"] = [
                run_closed_loop(scenario.with_proclivity("4", q), mode).feasible
                for q in (0.0, 0.2, 0.5, 0.8)
            ]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer values, no Table I")
    parser.add_argument("--json", type=Path, help="write the rows here")
    parser.add_argument("--scenario", type=Path, default=PAPER_SCENARIO)
    args = parser.parse_args()
    base = load_scenario(args.scenario)
    e_values = (0.2, 1.0) if args.quick else (0.1, 0.2, 0.5, 1.0, 2.0)
    t_values = (4.0,) if args.quick else (3.9, 4.0, 4.5, 5.0, 6.0)
    started = time.perf_counter()
    rows = [
        row(with_values(base, "compliance", e_max=e), "e_max", e, not args.quick) for e in e_values
    ]
    rows += [
        row(with_values(base, "maneuver", maneuver_time_max_s=t), "T_s", t, not args.quick)
        for t in t_values
    ]
    print(
        f"{'parameter':>9} {'value':>6} {'C':>7} {'c_4':>7} {'Mbar_4':>7} {'t^l':>5}  "
        "Table I feasible q=0,0.2,0.5,0.8 (ccc | baseline)"
    )
    for r in rows:
        table = ""
        if "ccc_feasible" in r:
            table = (
                " ".join("Y" if f else "n" for f in r["ccc_feasible"])
                + " | "
                + " ".join("Y" if f else "n" for f in r["baseline_feasible"])
            )
        t_l = "-" if r["t_lateral_s"] is None else f"{r['t_lateral_s']:.1f}"
        print(
            f"{r['parameter']:>9} {r['value']:>6} {r['C_final']:7.3f} {r['c4_final']:7.3f} "
            f"{r['Mbar4_final']:7.3f} {t_l:>5}  {table}"
        )
    print(f"({time.perf_counter() - started:.0f} s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows}, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
