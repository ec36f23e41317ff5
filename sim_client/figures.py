"""The figures of a run, as a paper reader would print them: one colour per vehicle in
every figure, the paper's symbols, units on every axis, the lane change visible (lateral
position), an infeasible maneuver marked; and the maneuver as an animated GIF."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from sim.results import RunResult  # noqa: E402
from sim.scenario import Scenario  # noqa: E402

PALETTE = [matplotlib.colormaps["tab10"](i) for i in range(10)]
OBSTACLE_COLOUR = "0.45"
INFEASIBLE = "infeasible: C could not merge within T"
DPI = 120


def vehicle_colours(scenario: Scenario) -> dict[str, str | tuple[float, ...]]:
    """Each vehicle's colour, the same in every figure of every run of the scenario."""
    colours: dict[str, str | tuple[float, ...]] = {}
    moving = [v for v in scenario.vehicles if v.kind != "obstacle"]
    for index, v in enumerate(moving):
        colours[v.id] = PALETTE[index % len(PALETTE)]
    colours[scenario.obstacle.id] = OBSTACLE_COLOUR
    return colours


def label(result: RunResult, vehicle_id: str) -> str:
    """ "HDV 4" in the paper's numbering of S(t_0); C and U by their ids."""
    kind = result.scenario.vehicle(vehicle_id).kind
    number = result.numbering.get(vehicle_id)
    if vehicle_id == result.scenario.merging.id:
        return f"CAV {vehicle_id} (merging)"
    if kind == "obstacle":
        return f"{vehicle_id} (slow vehicle)"
    return f"{kind} {number}" if number is not None else f"{kind} {vehicle_id}"


def infeasible_note(result: RunResult) -> str:
    t_max = result.scenario.maneuver.maneuver_time_max_s
    return f"{INFEASIBLE} = {t_max:g} s"


def _mark(fig: Figure, result: RunResult, title: str) -> None:
    """The figure's title (the scenario's name and the controllers), and the infeasible
    case said plainly on the figure."""
    fig.suptitle(f"{title}: scenario {result.scenario.meta.name}, controllers {result.mode}")
    if not result.feasible:
        fig.text(
            0.5,
            0.5,
            infeasible_note(result),
            ha="center",
            va="center",
            fontsize=13,
            color="#b00020",
            alpha=0.85,
            bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "#b00020"},
        )


def _t_lateral(ax: Axes, result: RunResult) -> None:
    if result.t_lateral_s is not None:
        ax.axvline(result.t_lateral_s, color="0.3", lw=0.8, ls=":", label="$t^l$")


def _finish(fig: Figure, axes: Sequence[Axes], path: Path) -> None:
    for ax in axes:
        ax.set_xlabel("$t$ [s]")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_positions(result: RunResult, path: Path) -> None:
    """Fig. 3: longitudinal position, speed and lateral position of every vehicle."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    colours = vehicle_colours(result.scenario)
    times = result.trace.times_s
    for vid, states in result.trace.states.items():
        style = "--" if result.scenario.vehicle(vid).kind == "obstacle" else "-"
        kw = {"color": colours[vid], "label": label(result, vid)}
        axes[0].plot(times, [s.x_m for s in states], style, **kw)
        axes[1].plot(times, [s.speed_mps for s in states], style, **kw)
        axes[2].plot(times, [s.y_m for s in states], style, **kw)
    for ax in axes:
        _t_lateral(ax, result)
    axes[0].set(ylabel="$x_i$ [m]", title="Longitudinal position")
    axes[1].set(ylabel="$v_i$ [m/s]", title="Speed")
    lane = result.scenario.road.lane_width_m
    axes[2].set(ylabel="$y_i$ [m]", title="Lateral position (the lane change)")
    axes[2].set_ylim(-0.5 * lane, 1.5 * lane)
    axes[2].set_yticks([0.0, lane], ["slow lane 0", f"fast lane {lane:g}"])
    axes[0].legend(fontsize=7)
    _mark(fig, result, "Positions and speeds")
    _finish(fig, axes, path)


def agents_of(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Every agent measured at some tick, in the order they were first measured (S(t)
    changes: an agent that joined or left is measured at some ticks only)."""
    return list(dict.fromkeys(vid for r in rows for vid in r["Mbar"]))


def _at(values: dict[str, float], vehicle_id: str) -> float:
    """An agent's value at a tick, NaN (a gap in its line) when it was not in S(t)."""
    return values.get(vehicle_id, math.nan)


def plot_compliance(result: RunResult, path: Path) -> None:
    """Fig. 4: M̄_i(k) of every agent, C(k), and c_i(k) of the human drivers."""
    rows = result.series()["compliance"]
    t = [r["t_s"] for r in rows]
    colours = vehicle_colours(result.scenario)
    humans = [v.id for v in result.scenario.fast_lane if v.kind == "HDV"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0))
    for vid in agents_of(rows):
        axes[0].plot(
            t, [_at(r["Mbar"], vid) for r in rows], color=colours[vid], label=label(result, vid)
        )
    axes[0].set(ylabel=r"$\bar{M}_i(k)$ [-]", title=r"Compliance behaviour $\bar{M}_i$")
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].plot(t, [r["C"] for r in rows], color="k", label="$C(k)$")
    axes[1].set(ylabel="$C(k)$ [-]", title="Global cost $C(k)$ (eq. 1)")
    for vid in humans:
        axes[2].plot(
            t, [_at(r["c"], vid) for r in rows], color=colours[vid], label=label(result, vid)
        )
    axes[2].set(ylabel="$c_i(k)$ [-]", title="Individual costs $c_i(k)$ (eq. 2)")
    for ax in axes:
        _t_lateral(ax, result)
    axes[0].legend(fontsize=7)
    if humans:
        axes[2].legend(fontsize=7)
    _mark(fig, result, "Compliance and costs")
    _finish(fig, axes, path)


def plot_probability(results: Sequence[RunResult], path: Path) -> None:
    """Fig. 5: P_i of the human drivers, one panel per controller mode."""
    fig, axes = plt.subplots(1, len(results), figsize=(4.6 * len(results), 3.9), squeeze=False)
    for ax, result in zip(axes[0], results, strict=True):
        rows = result.series()["compliance"]
        t = [r["t_s"] for r in rows]
        colours = vehicle_colours(result.scenario)
        for v in result.scenario.fast_lane:
            if v.kind == "HDV":
                ax.plot(
                    t,
                    [_at(r["P"], v.id) for r in rows],
                    color=colours[v.id],
                    label=label(result, v.id),
                )
        ax.set_ylim(-0.05, 1.05)
        ax.set(ylabel="$P_i(k)$ [-]", title=f"$P_i$, controllers: {result.mode}")
        if not result.feasible:
            ax.text(0.5, 0.5, "infeasible", transform=ax.transAxes, ha="center", color="#b00020")
        ax.legend(fontsize=7)
    fig.suptitle(f"Compliance probabilities: scenario {results[0].scenario.meta.name}")
    _finish(fig, list(axes[0]), path)
