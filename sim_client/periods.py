"""Driving periods one after another (the paper's "subsequent maneuvers").

Each period is a fresh lane change with new random traffic (seeded), by the same drivers:
their wallets carry over, and so do the costs C, c_i and the averages M̄_i the SP ended the
previous period with. Two kinds of human driver show what the refundable toll does over
time: *responsive* ones react to the costs as the scenario assumes, *stubborn* ones barely.
Infeasible draws are reported as such, never dropped.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from planner.compliance import ControllerMode  # noqa: E402
from sim.results import RunResult  # noqa: E402
from sim.scenario import Scenario, parse_scenario, random_scenario  # noqa: E402
from sim_client.runner import Fleet, Service, play  # noqa: E402

# (id, kind, proclivity q_i, response weights (w_c, w_i) or None for the scenario's)
DRIVERS: tuple[tuple[str, str, float, tuple[float, float] | None], ...] = (
    ("responsive-1", "HDV", 0.3, None),
    ("responsive-2", "HDV", 0.5, None),
    ("stubborn-1", "HDV", 0.0, (0.05, 0.05)),
    ("cav-1", "CAV", 1.0, None),
    ("cav-2", "CAV", 1.0, None),
)


# every driver of the fleet takes part in every period's maneuver
WIDE_SENSORS = {"maneuver": {"sensor_rear_m": 1000.0, "sensor_front_m": 1000.0}}


def period_scenario(base: Scenario, seed: int, period: int) -> Scenario:
    """New traffic for period ``period``: random positions and speeds, the same drivers in
    a random order."""
    draw = random_scenario(seed * 1000 + period, len(DRIVERS), 0.5, base)
    order = np.random.default_rng(seed * 1000 + period).permutation(len(DRIVERS))
    lane = sorted(draw.fast_lane, key=lambda v: -v.x_m)
    vehicles = []
    for slot, driver_index in zip(lane, order, strict=True):
        vid, kind, q, weights = DRIVERS[int(driver_index)]
        entry = slot.model_dump(mode="json") | {
            "id": vid,
            "kind": kind,
            "proclivity": q,
            "response_weights": weights,
        }
        entry["desired_speed_mps"] = 30.0 if kind == "CAV" else slot.speed_mps
        vehicles.append(entry)
    data = draw.model_dump(mode="json")
    others = [v for v in data["vehicles"] if v["role"] == "merging" or v["kind"] == "obstacle"]
    data["vehicles"] = vehicles + others
    data["meta"]["name"] = f"periods-{seed}-{period}"
    return parse_scenario(data, f"period {period}")


def run_periods(
    service: Service,
    base: Scenario,
    periods: int,
    seed: int,
    toll_tokens: int = 20,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    fleet = Fleet()
    rows: list[dict[str, Any]] = []
    previous: str | None = None
    humans = [d[0] for d in DRIVERS if d[1] == "HDV"]
    config: dict[str, Any] = dict(WIDE_SENSORS)
    if base.learning.learns:  # the scenario's [learning] section (docs/learning.md)
        config["learning"] = base.learning.model_dump(mode="json", include=LEARNING_CONFIG)
    for period in range(1, periods + 1):
        scenario = period_scenario(base, seed, period)
        run_id = f"period-{seed}-{period}-{fleet.clock_s:.0f}"
        if progress:
            progress(f"period {period}/{periods}")
        result: RunResult = play(
            service,
            scenario,
            ControllerMode.BOTH,
            run_id,
            fleet,
            toll_tokens=toll_tokens,
            top_up_tokens=100 if period == 1 else 0,
            continue_from_period=previous,
            config=config,
        )
        summary = result.summary()
        first = result.assessed()[0].assessment
        assert first is not None
        rows.append(
            {
                "period": period,
                "feasible": summary["feasible"],
                "merging_pair_ids": summary["merging_pair_ids"],
                "maneuver_time_s": summary["maneuver_time_s"],
                "energy": summary["energy"],
                "ledger_verified": summary["ledger_verified"],
                "drivers": {
                    h: {
                        "P_start": first.agents[h].compliance_probability,
                        "P_driver_start": _first(result.trace.probability.get(h)),
                        "P_end": summary["P_final"][h],
                        "c_end": summary["c_final"][h],
                        "Mbar_end": summary["Mbar_final"][h],
                        **summary["tokens"].get(h, {}),
                        "wallet_tokens": service.auditor.wallet(h).available_tokens,
                        **(learned_of(service, h) if base.learning.learns else {}),
                    }
                    for h in humans
                },
            }
        )
        previous = run_id
    return rows


LEARNING_CONFIG = {"mode", "stubborn_toll", "min_success", "forecast_tolerance"}
"""The [learning] values the operator's configuration carries (wire.config.LearningConfig)."""


def learned_of(service: Service, driver: str) -> dict[str, Any]:
    """What the SP has learned of the driver after the period (nothing yet: empty)."""
    from sim_client.sdk import NotFound

    try:
        model = service.auditor.driver_model(driver)
    except NotFound:
        return {}
    return {
        "learned_P_zero_costs": model.compliance_at_zero_costs,
        "learned_stubborn": model.stubborn,
        "learned_maneuvers": model.maneuvers,
    }


def _first(values: list[float] | None) -> float | None:
    return values[0] if values else None


PERIOD_COLUMNS = ("period", "feasible", "maneuver_time_s", "energy")
DRIVER_COLUMNS = ("P_start", "P_end", "c_end", "Mbar_end", "forfeited", "refunded")


def write_periods(rows: list[dict[str, Any]], out: Path) -> None:
    """periods.json, periods.csv (a row per period and driver) and periods.png."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "periods.json").write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    humans = list(rows[0]["drivers"])
    with (out / "periods.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow([*PERIOD_COLUMNS, "driver", *DRIVER_COLUMNS, "wallet"])
        for row in rows:
            for h in humans:
                d = row["drivers"][h]
                writer.writerow(
                    [row[c] for c in PERIOD_COLUMNS]
                    + [h, *(d.get(c) for c in DRIVER_COLUMNS), d["wallet_tokens"]]
                )
    plot_periods(rows, humans, out / "periods.png")


def plot_periods(rows: list[dict[str, Any]], humans: list[str], path: Path) -> None:
    periods = [r["period"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for h in humans:
        line = axes[0].plot(
            periods, [r["drivers"][h]["P_driver_start"] for r in rows], "o-", label=f"{h} (driver)"
        )
        axes[0].plot(
            periods,
            [r["drivers"][h]["P_start"] for r in rows],
            ":",
            color=line[0].get_color(),
            label=f"{h} (SP's estimate)",
        )
        axes[1].plot(
            periods,
            [r["drivers"][h].get("forfeited", 0) for r in rows],
            "o-",
            label=f"{h} forfeited",
        )
    axes[0].set_title("P_i at the start of each period")
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].set_title("tokens forfeited per period (of the toll)")
    axes[2].plot(
        periods, [r["maneuver_time_s"] or np.nan for r in rows], "o-", label="maneuver time [s]"
    )
    axes[2].plot(periods, [r["energy"] or np.nan for r in rows], "s-", label="triplet energy")
    axes[2].set_title("maneuver time and energy (gaps: infeasible)")
    for ax in axes:
        ax.set_xlabel("period")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
