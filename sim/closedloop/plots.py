"""Closed-loop trace plots (the ego's path over the true map and the maps it saw) and animations."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLOURS = {"ped_crossing": "tab:blue", "divider": "tab:orange", "boundary": "tab:red", "centerline": "tab:green"}


def plot_trace(trace: dict, metrics: dict, path: str | Path) -> None:
    """One PNG: true map in grey, seen maps in colour, the ego's path in black."""
    ego = np.array(trace["ego"])
    fig, ax = plt.subplots(figsize=(12, 4.5))
    static = trace["static"]
    for line in static.boundaries + static.dividers:
        ax.plot(line[:, 0], line[:, 1], color="0.75", lw=1.0, zorder=1)
    for label, points in trace["seen"]:
        ax.plot(points[:, 0], points[:, 1], color=COLOURS[label], lw=0.8, alpha=0.6, zorder=2)
    ax.plot(ego[:, 0], ego[:, 1], color="black", lw=2.0, zorder=3, label="ego path")
    ax.plot(*ego[0], "o", color="black")
    margin = 40.0
    ax.set_xlim(ego[:, 0].min() - margin, ego[:, 0].max() + margin)
    ax.set_ylim(ego[:, 1].min() - margin / 2, ego[:, 1].max() + margin / 2)
    ax.set_aspect("equal")
    ax.set_title(f"{trace['scenario']} seed {trace['seed']}: score {metrics['score']:.2f}, "
                 f"collisions {metrics['at_fault_collisions']}, drivable {metrics['drivable_area_compliance']:.0f}, "
                 f"progress {metrics['progress']:.2f}  (grey: true map; colour: maps the planner saw)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


def animate_trace(trace: dict, metrics: dict, path: str | Path, view: float = 45.0, fps: float = 4.0) -> None:
    """An animated GIF of one episode from ``trace["frames"]``: a window of ``view`` metres either
    side of the ego, the true map in grey, the map the planner saw at that step in colour, the
    ego (black) and the other road users (pedestrians purple) as boxes."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Polygon

    from sim.closedloop.trace import box_corners

    frames = trace["frames"]
    if not frames:
        raise ValueError("animate_trace: the trace has no frames (drive the episode with a trace)")
    static = trace["static"]
    fig, ax = plt.subplots(figsize=(8, 5))

    def draw(k: int):
        ax.clear()
        frame = frames[k]
        for line in static.boundaries + static.dividers + static.crossings:
            ax.plot(line[:, 0], line[:, 1], color="0.75", lw=1.0, zorder=1)
        for label, points in frame["seen"]:
            ax.plot(points[:, 0], points[:, 1], color=COLOURS[label], lw=1.2, alpha=0.8, zorder=2)
        for x, y, heading, length, width, kind in frame["boxes"]:
            corners = box_corners(np.asarray(x), np.asarray(y), np.asarray(heading), length, width)
            colour = {"ego": "black", "pedestrian": "tab:purple"}.get(kind, "tab:gray")
            ax.add_patch(Polygon(corners, closed=True, color=colour, alpha=0.9, zorder=3))
        x, y = frame["boxes"][0][:2]
        ax.set_xlim(x - view, x + view)
        ax.set_ylim(y - view * 0.6, y + view * 0.6)
        ax.set_aspect("equal")
        ax.set_title(f"{trace['scenario']} seed {trace['seed']}, t = {frame['time']:.1f} s "
                     f"(episode score {metrics['score']:.2f})")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")

    animation = FuncAnimation(fig, draw, frames=len(frames))
    animation.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
