"""A co-simulation's files: the modes side by side (``summary.json``, ``table.md``), each
mode's trajectories (CSV) and maneuvers, and the figures: a time-space diagram per lane
coloured by speed, throughput and mean speed over time, the forfeited tokens by driver
class."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from planner.record import TickRecord  # noqa: E402
from sim_client.replay import money_of, sumo_frames, write_replay  # noqa: E402
from sim_client.sumo.anatomy import Anatomy, blockers_of  # noqa: E402
from sim_client.sumo.run import ModeRun  # noqa: E402
from sim_client.sumo.scenario import CoScenario  # noqa: E402
from wire.live import MoneyRead, TripMoney  # noqa: E402

DPI = 110
ROWS = [
    ("throughput through the bottleneck (veh/h)", "throughput_veh_per_h"),
    ("travel time, mean (s)", "travel_time_mean_s"),
    ("travel time, p95 (s)", "travel_time_p95_s"),
    ("mean speed (m/s)", "speed_mean_mps"),
    ("lane changes completed (SP)", "lane_changes_completed"),
    ("lane changes failed", "lane_changes_failed"),
    ("CAVs that asked / changed lanes under the SP", "lane_change_requests"),
    ("share of requested lane changes completed", "lane_changes_completed_share"),
    ("request to lane change, p50 / p95 (s)", "request_to_change_s"),
    ("CAVs into the fast lane (any model)", "cav_lane_changes"),
    ("emergency braking (SUMO)", "emergency_braking"),
    ("collisions (SUMO)", "collisions"),
    ("teleports (SUMO)", "teleports"),
    ("minimum time headway (s)", "min_time_headway_s"),
    ("fuel (g per vehicle-km, HBEFA4)", "fuel_g_per_veh_km"),
    ("CO2 (g per vehicle-km, HBEFA4)", "co2_g_per_veh_km"),
    ("ledger verified", "ledger_verified"),
]
TITLES = {
    "sp": "SP with compliance control",
    "sp_fixed_p": "SP, P fixed at q (no control)",
    "sp_traffic": "SP, traffic mode",
    "lc2013": "LC2013 alone (no SP)",
    "lc2013_tuned": "LC2013 tuned (no SP)",
    "sl2015": "SL2015 alone (no SP)",
}


def cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, float):
        return f"{value:,.2f}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def _value(summary: dict[str, Any], key: str) -> str:
    if key == "lane_change_requests":
        return f"{cell(summary.get(key))} / {cell(summary.get('lane_changes_by_sp'))}"
    if key == "request_to_change_s":
        return f"{cell(summary.get(key + '_p50'))} / {cell(summary.get(key + '_p95'))}"
    return cell(summary.get(key))


MANEUVER_COLUMNS = [
    "maneuver",
    "cav",
    "outcome",
    "cause",
    "t0_s",
    "ticks",
    "pair",
    "t_lateral_s",
    "request_to_change_s",
    "ticks_held_by",
    "participants",
    "detail",
]


def table_rows(runs: list[ModeRun]) -> list[list[str]]:
    rows = [[label, *(_value(r.summary, key) for r in runs)] for label, key in ROWS]
    causes = sorted({c for r in runs for c in r.summary.get("maneuver_causes", {})})
    for cause in causes:
        values = [r.summary.get("maneuver_causes", {}).get(cause, 0) for r in runs]
        rows.append([f"maneuvers ended: {cause}", *(cell(v) for v in values)])
    classes = sorted({c for r in runs for c in r.summary["tokens"]})
    for cls in classes:
        for part in ("committed", "forfeited", "refunded"):
            values = [r.summary["tokens"].get(cls, {}).get(part) for r in runs]
            rows.append([f"tokens {part}, {cls}", *(cell(v) for v in values)])
    return rows


def markdown_table(co: CoScenario, runs: list[ModeRun]) -> str:
    head = ["", *(TITLES.get(r.mode.value, r.mode.value) for r in runs)]
    lines = [
        f"# {co.meta.name}: {co.meta.description}",
        "",
        f"seed {co.meta.seed}, {co.sumo.duration_s:g} s simulated, step {co.sumo.step_s:g} s",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in table_rows(runs)]
    return "\n".join(lines) + "\n"


def write_outputs(co: CoScenario, runs: list[ModeRun], folder: Path, about: dict[str, Any]) -> None:
    summary = {**about, "modes": {r.mode.value: r.summary for r in runs}}
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (folder / "table.md").write_text(markdown_table(co, runs))
    for r in runs:
        target = folder / r.mode.value
        _trajectories(r, target / "trajectories.csv")
        _maneuvers(r, target / "maneuvers.csv")
        lane_changes_csv(r.log.anatomy, target / "lane_changes.csv")
        if r.log.trajectories:
            time_space(co, r, target / "time_space.png")
            write_replay(target, sumo_frames(co, r), sumo_money(r))  # `ccc view`
    over_time(co, runs, folder / "over_time.png")
    if any(r.log.maneuvers for r in runs):
        causes_figure(co, runs, folder / "causes.png")
    if any(r.log.forfeited for r in runs):
        forfeited(runs, folder / "forfeited_tokens.png")
    if any(r.regions for r in runs):
        for r in runs:
            if r.regions:
                regions_csv(r, folder / r.mode.value / "regions.csv")
        regions_figure(runs, folder / "regions.png")


def sumo_money(run: ModeRun) -> MoneyRead:
    """The trips' tokens by driver class (each class's settled trips summed)."""
    trips = [
        TripMoney(
            period_id=f"{cls} drivers' trips",
            status="closed",
            committed_tokens=c,
            forfeited_tokens=f,
            refunded_tokens=r,
        )
        for cls, (c, f, r) in sorted(run.log.tokens.items())
    ]
    return money_of(trips)


def _trajectories(run: ModeRun, path: Path) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["t_s", "vehicle", "kind", "x_m", "y_m", "lane", "speed_mps", "accel_mps2"])
        for t, vid, kind, x, y, lane, v, a in run.log.trajectories:
            writer.writerow(
                [f"{t:.1f}", vid, kind, f"{x:.3f}", f"{y:.3f}", lane, f"{v:.3f}", f"{a:.3f}"]
            )


def _maneuvers(run: ModeRun, path: Path) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(MANEUVER_COLUMNS)
        for m in run.log.maneuvers:
            pair = m.pair()
            first = run.log.anatomy.cav(m.cav).first_request_s
            at = m.lateral_at_s()
            waited = None if at is None or first is None else round(at - first, 6)
            writer.writerow(
                [
                    m.id,
                    m.cav,
                    m.outcome,
                    m.cause,
                    f"{m.start_s:.1f}",
                    len(m.records),
                    "" if pair is None else f"{pair[0]}-{pair[1]}",
                    cell(m.t_lateral_s()),
                    cell(waited),
                    _held_by(m.records),
                    " ".join(m.participants),
                    m.detail,
                ]
            )


def _held_by(records: list[TickRecord]) -> str:
    """The ticks each verdict held C back: ``eq20_rear:12 no_gap_rear:3``."""
    return " ".join(f"{b.value}:{n}" for b, n in blockers_of(records).most_common())


def lane_changes_csv(anatomy: Anatomy, path: Path) -> None:
    """Every CAV that asked or was released at the lane drop: its way to the fast lane."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                "cav",
                "outcome",
                "first_request_s",
                "attempts",
                "changed_s",
                "request_to_change_s",
                "released_s",
                "last_cause",
                "waiting",
            ]
        )
        for c in sorted(anatomy.cavs.values(), key=lambda c: (c.first_request_s or 1e9, c.cav)):
            writer.writerow(
                [
                    c.cav,
                    c.outcome,
                    cell(c.first_request_s),
                    c.attempts,
                    cell(c.changed_s),
                    cell(c.request_to_change_s),
                    cell(c.released_s),
                    c.last_cause,
                    c.waiting,
                ]
            )


def causes_figure(co: CoScenario, runs: list[ModeRun], path: Path) -> None:
    """How the maneuvers ended, by cause and mode, and the time from a CAV's first request
    to its lane change (the share of the CAVs that asked, against the time)."""
    sp_runs = [r for r in runs if r.log.anatomy.cavs]
    causes = sorted({c for r in sp_runs for c in r.log.anatomy.maneuver_causes})
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5))
    height = 0.8 / max(len(sp_runs), 1)
    for n, r in enumerate(sp_runs):
        counts = [r.log.anatomy.maneuver_causes.get(c, 0) for c in causes]
        left.barh(
            np.arange(len(causes)) + n * height,
            counts,
            height,
            label=TITLES.get(r.mode.value, r.mode.value),
        )
        asked = [c for c in r.log.anatomy.cavs.values() if c.attempts]
        waits = sorted(c.request_to_change_s for c in asked if c.request_to_change_s is not None)
        if asked:
            share = np.arange(1, len(waits) + 1) / len(asked)
            right.step(
                [0.0, *waits],
                [0.0, *share],
                where="post",
                label=TITLES.get(r.mode.value, r.mode.value),
            )
    left.set_yticks(np.arange(len(causes)) + height * (len(sp_runs) - 1) / 2, causes)
    left.set_xlabel("maneuvers")
    left.set_title("how the maneuvers ended", fontsize=10, loc="left")
    right.set_xlabel("first request to lane change (s)")
    right.set_ylabel("share of the CAVs that asked")
    right.set_ylim(0, 1.02)
    right.set_title("CAVs changed lanes under the SP", fontsize=10, loc="left")
    left.legend(fontsize=8)
    fig.suptitle(f"{co.meta.name}: the anatomy of the lane changes")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def time_space(co: CoScenario, run: ModeRun, path: Path) -> None:
    """Position against time, one panel per lane, every vehicle's samples coloured by its
    speed."""
    rows = run.log.trajectories
    t = np.array([r[0] for r in rows])
    x = np.array([r[3] for r in rows])
    lane = np.array([r[5] for r in rows])
    v = np.array([r[6] for r in rows])
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True, sharey=True)
    for ax, index, name in ((axes[0], 1, "fast lane"), (axes[1], 0, "slow lane")):
        on = lane == index
        points = ax.scatter(
            t[on],
            x[on],
            c=v[on],
            s=0.6,
            cmap="viridis_r",
            vmin=0,
            vmax=co.road.speed_limit_mps,
            rasterized=True,
        )
        ax.set_ylabel("x (m)")
        ax.set_title(f"{name}", fontsize=10, loc="left")
        if co.road.lane_drop_m is not None:
            ax.axhline(co.road.lane_drop_m - co.road.origin_m, color="0.3", lw=0.8, ls="--")
    axes[1].set_xlabel("t (s)")
    fig.colorbar(points, ax=axes, label="speed (m/s)")
    drop = " (dashed: the lane drop)" if co.road.lane_drop_m is not None else ""
    fig.suptitle(f"{co.meta.name}: {TITLES.get(run.mode.value, run.mode.value)}{drop}")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def over_time(co: CoScenario, runs: list[ModeRun], path: Path) -> None:
    """Throughput through the bottleneck (per minute, as veh/h) and mean speed."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    bins = np.arange(0.0, co.sumo.duration_s + 60.0, 60.0)
    for r in runs:
        counts, _ = np.histogram(r.log.crossings, bins=bins)
        top.step(
            bins[:-1], counts * 60.0, where="post", label=TITLES.get(r.mode.value, r.mode.value)
        )
        series = np.array(r.log.series) if r.log.series else np.zeros((0, 3))
        bottom.plot(series[:, 0], series[:, 2], lw=1, label=TITLES.get(r.mode.value, r.mode.value))
    top.set_ylabel("throughput (veh/h)")
    bottom.set_ylabel("mean speed (m/s)")
    bottom.set_xlabel("t (s)")
    top.legend(fontsize=8)
    fig.suptitle(f"{co.meta.name}: throughput through the bottleneck and mean speed")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def forfeited(runs: list[ModeRun], path: Path) -> None:
    """Tokens each settled toll forfeited, by driver class and mode."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    groups = [(r.mode.value, cls, vals) for r in runs for cls, vals in r.log.forfeited.items()]
    ax.boxplot([g[2] for g in groups], tick_labels=[f"{g[0]}\n{g[1]}" for g in groups])
    ax.set_ylabel("tokens forfeited per toll")
    ax.set_title("Forfeited tokens by driver class")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def regions_csv(run: ModeRun, path: Path) -> None:
    """Each region's C(k) instant by instant: C in force at t_k, C after it, the agents
    that moved it (``agent:M`` each)."""
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["region_id", "time_s", "cost_before", "cost_after", "movers"])
        for region_id, rows in run.regions.items():
            for row in rows:
                movers = " ".join(f"{m.agent_id}:{m.compliance:.4f}" for m in row.movers)
                writer.writerow(
                    [region_id, f"{row.time_s:.3f}", row.cost_before, row.cost_after, movers]
                )


def regions_figure(runs: list[ModeRun], path: Path) -> None:
    """C(k) per region over the run, a panel per SP mode, a line per region."""
    shown = [r for r in runs if r.regions]
    fig, axes = plt.subplots(len(shown), 1, figsize=(9, 2.6 * len(shown)), squeeze=False)
    for ax, r in zip(axes[:, 0], shown, strict=True):
        for region_id, rows in r.regions.items():
            times, costs = [row.time_s for row in rows], [row.cost_before for row in rows]
            ax.plot(times, costs, lw=1, label=region_id)
        ax.set_title(TITLES.get(r.mode.value, r.mode.value), fontsize=9)
        ax.set_ylabel("C(k)")
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle("The global cost C(k) per region of road")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
