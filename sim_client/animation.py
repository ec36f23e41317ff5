"""The maneuver seen from above, as an animated GIF: the two lanes, every vehicle in its
colour (the figures' colours), the time and the phase. matplotlib draws the road, the
legend and the axes once; each frame redraws only the vehicles and the clock on that
background (blitting), and pillow writes the frames."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from PIL import Image  # noqa: E402

from sim.results import RunResult  # noqa: E402
from sim_client.figures import infeasible_note, label, vehicle_colours  # noqa: E402

LENGTH_M, WIDTH_M = 4.5, 1.8
"""The drawn size of a vehicle."""
MAX_FRAMES = 400
DPI = 90


def animate(result: RunResult, path: Path, fps: int = 10) -> None:
    """Write the run as a GIF, one frame per sampling time (at most ``MAX_FRAMES``)."""
    scenario, trace = result.scenario, result.trace
    lane = scenario.road.lane_width_m
    colours = vehicle_colours(scenario)
    xs = [s.x_m for states in trace.states.values() for s in states]
    fig, ax = plt.subplots(figsize=(10, 2.8), dpi=DPI)
    canvas = FigureCanvasAgg(fig)
    ax.set_xlim(min(xs) - LENGTH_M - 2.0, max(xs) + 2.0)
    ax.set_ylim(-0.75 * lane, 1.75 * lane)
    ax.set(xlabel="$x$ [m]", ylabel="$y$ [m]")
    for edge in (-0.5 * lane, 1.5 * lane):
        ax.axhline(edge, color="k", lw=1.2)
    ax.axhline(0.5 * lane, color="k", lw=0.8, ls=(0, (6, 6)))
    boxes: dict[str, Rectangle] = {}
    for vid in trace.states:
        box = Rectangle((0, 0), LENGTH_M, WIDTH_M, rotation_point="center", color=colours[vid])
        box.set_label(label(result, vid))
        box.set_animated(True)
        boxes[vid] = box
        ax.add_patch(box)
    fig.legend(handles=list(boxes.values()), fontsize=7, loc="upper center", ncol=4)
    clock = ax.text(0.99, 0.06, "", transform=ax.transAxes, ha="right", fontsize=9)
    clock.set_animated(True)
    if not result.feasible:
        ax.text(
            0.5,
            0.45,
            infeasible_note(result),
            transform=ax.transAxes,
            ha="center",
            color="#b00020",
            fontsize=10,
        )
    fig.tight_layout(rect=(0, 0, 1, 0.78))
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    step = max(1, math.ceil(len(trace.times_s) / MAX_FRAMES))
    frames = []
    for frame in range(0, len(trace.times_s), step):
        canvas.restore_region(background)
        for vid, box in boxes.items():
            s = trace.states[vid][frame]
            box.set_xy((s.x_m - LENGTH_M, s.y_m - WIDTH_M / 2))
            box.set_angle(math.degrees(s.heading_rad))
            ax.draw_artist(box)
        t = trace.times_s[frame]
        lateral = result.t_lateral_s is not None and t >= result.t_lateral_s - 1e-9
        clock.set_text(f"t = {t:.1f} s" + ("  (lateral move)" if lateral else ""))
        ax.draw_artist(clock)
        frames.append(
            Image.frombuffer(
                "RGBA", canvas.get_width_height(), bytes(canvas.buffer_rgba())
            ).convert("RGB")
        )
    plt.close(fig)
    frames[0].save(
        path, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0
    )
