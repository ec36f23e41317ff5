"""S(t) at every tick of a run through the service: who was in the candidate set (eq. 12),
who joined and who left (Step 4), as the service stored it; its JSON, CSV and figure.

The members are the fast-lane vehicles the SP plans for after tick k (C and U take part
throughout and are left out); ``joined`` and ``left`` compare them with the tick before
(with S(t_0), the request's, at k = 0). The window [x_C - L_r, x_U + L_f] is drawn from the
trace: C's and U's positions at each t_k.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sim.results import RunResult  # noqa: E402
from sim_client.figures import DPI, vehicle_colours  # noqa: E402

JSON_NAME, CSV_NAME, FIGURE_NAME = "membership.json", "membership.csv", "membership.png"
JOINED, LEFT = "#1b7f3b", "#b00020"


@dataclass(frozen=True)
class Membership:
    k: int
    t_s: float
    """t_k - t_0, on the sampling grid."""
    members: list[str]
    joined: list[str]
    left: list[str]


def membership(result: RunResult) -> list[Membership]:
    """S(t_k) after every tick, from the participants the service stored (empty for a run
    that did not record them: in-process, or on the wall clock)."""
    if not result.participants:
        return []
    scenario = result.scenario
    fixed = {scenario.merging.id, scenario.obstacle.id}
    step = scenario.maneuver.sampling_period_s
    start = result.records[0].time_s
    rows: list[Membership] = []
    before: list[str] | None = None
    for record, participants in zip(result.records, result.participants, strict=True):
        members = [v for v in participants if v not in fixed]
        previous = members if before is None else before
        rows.append(
            Membership(
                k=record.k,
                t_s=round(round((record.time_s - start) / step) * step, 9),
                members=members,
                joined=[v for v in members if v not in previous],
                left=[v for v in previous if v not in members],
            )
        )
        before = members
    return rows


def changes(rows: list[Membership]) -> list[tuple[int, str, str]]:
    """(k, "joined" or "left", vehicle) for every change of S(t), in order."""
    found = []
    for row in rows:
        found += [(row.k, "joined", v) for v in row.joined]
        found += [(row.k, "left", v) for v in row.left]
    return found


def write_membership(result: RunResult, out: Path) -> bool:
    """membership.json, membership.csv and membership.png; False (nothing written) when
    the run recorded no participants."""
    rows = membership(result)
    if not rows:
        return False
    data = {
        "scenario": result.scenario.meta.name,
        "window": {
            "rear_m": result.scenario.maneuver.sensor_rear_m,
            "front_m": result.scenario.maneuver.sensor_front_m,
        },
        "ticks": [asdict(r) for r in rows],
    }
    (out / JSON_NAME).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    with (out / CSV_NAME).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["k", "t_s", "members", "joined", "left"])
        for r in rows:
            writer.writerow([r.k, r.t_s, " ".join(r.members), " ".join(r.joined), " ".join(r.left)])
    plot_membership(result, rows, out / FIGURE_NAME)
    return True


def plot_membership(result: RunResult, rows: list[Membership], path: Path) -> None:
    """Left: each fast-lane vehicle against t, a bar where it is in S(t), its joining (▲)
    and leaving (▼) marked. Right: x_i(t) with the window [x_C - L_r, x_U + L_f] shaded."""
    scenario = result.scenario
    colours = vehicle_colours(scenario)
    # back to front at t_0 (the front at the top); each by its id, not S(t_0)'s numbering,
    # which the vehicles that join do not have
    fast = [v.id for v in sorted(scenario.fast_lane, key=lambda v: v.x_m)]
    names = {v.id: f"{v.kind} {v.id}" for v in scenario.vehicles}
    names[scenario.merging.id] = f"CAV {scenario.merging.id} (merging)"
    names[scenario.obstacle.id] = f"{scenario.obstacle.id} (slow vehicle)"
    step = scenario.maneuver.sampling_period_s
    fig, (raster, positions) = plt.subplots(
        1, 2, figsize=(14, 4.6), gridspec_kw={"width_ratios": [1, 1.3]}
    )
    for row_index, vid in enumerate(fast):
        spans = [(r.t_s, step) for r in rows if vid in r.members]
        raster.broken_barh(spans, (row_index - 0.3, 0.6), color=colours[vid], alpha=0.8, lw=0)
        for r in rows:
            for marker, colour, ids in (("^", JOINED, r.joined), ("v", LEFT, r.left)):
                if vid in ids:
                    raster.plot(r.t_s, row_index + 0.45, marker, color=colour, ms=9)
                    raster.annotate(
                        f"k={r.k}",
                        (r.t_s, row_index + 0.45),
                        xytext=(6, -3),
                        textcoords="offset points",
                        fontsize=8,
                        color=colour,
                    )
    raster.set_yticks(range(len(fast)), [names[v] for v in fast])
    raster.set_ylim(-0.7, len(fast) - 0.2)
    raster.set(title="Membership of S(t) (▲ joined, ▼ left)", ylabel="fast-lane vehicle")
    times = result.trace.times_s
    c = [s.x_m for s in result.trace.states[scenario.merging.id]]
    u = [s.x_m for s in result.trace.states[scenario.obstacle.id]]
    rear, front = scenario.maneuver.sensor_rear_m, scenario.maneuver.sensor_front_m
    positions.fill_between(
        times,
        [x - rear for x in c],
        [x + front for x in u],
        color="0.85",
        label=r"$[x_C - L_r,\ x_U + L_f]$",
    )
    for vid, states in result.trace.states.items():
        style = "--" if vid == scenario.obstacle.id else "-"
        positions.plot(times, [s.x_m for s in states], style, color=colours[vid], label=names[vid])
    index = {round(t, 6): i for i, t in enumerate(times)}
    for r in rows:
        i = index.get(round(r.t_s, 6))
        if i is None:
            continue
        for vid in r.joined:
            positions.plot(times[i], result.trace.states[vid][i].x_m, "^", color=JOINED, ms=9)
        for vid in r.left:
            positions.plot(times[i], result.trace.states[vid][i].x_m, "v", color=LEFT, ms=9)
    positions.set(title="Positions and the window of eq. 12", ylabel="$x_i$ [m]")
    positions.legend(fontsize=7, loc="upper left")
    for ax in (raster, positions):
        if result.t_lateral_s is not None:
            ax.axvline(result.t_lateral_s, color="0.3", lw=0.8, ls=":")
        ax.set_xlabel("$t$ [s]")
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"S(t) re-formed at every tick (Step 4): scenario {scenario.meta.name}, "
        f"controllers {result.mode} (dotted: $t^l$)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
