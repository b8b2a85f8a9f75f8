"""Pictures: Maze2D rollouts on the maze (time coloured blue -> red, as the paper's
Figure 3), planned vs executed side by side, and score bar charts.

Uses `matplotlib.figure.Figure` directly (no pyplot global state); save with
`fig.savefig(path)`. Maze axes show the layout as its string reads: column j (y)
runs left to right, row i (x) top to bottom.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from dstacks_jax.envs.maze2d import MAZE_LAYOUTS, WALL_OFFSET, parse_layout

TIME_CMAP = LinearSegmentedColormap.from_list("blue_red", [(0.0, 0.2, 1.0), (1.0, 0.1, 0.0)])


def _walls(maze) -> np.ndarray:
    """maze: a Maze2D env (possibly wrapped), a name ("umaze" / "maze2d-umaze") or a
    [W, H] bool wall grid."""
    if isinstance(maze, str):
        key = maze.removeprefix("maze2d-").split("-v")[0]
        if key not in MAZE_LAYOUTS:
            raise ValueError(f"maze must be one of {sorted(MAZE_LAYOUTS)}, got {maze!r}")
        return parse_layout(MAZE_LAYOUTS[key])[0]
    if hasattr(maze, "walls"):
        return np.asarray(maze.walls)
    walls = np.asarray(maze, bool)
    if walls.ndim != 2:
        raise ValueError(f"wall grid must be [W, H], got shape {walls.shape}")
    return walls


def draw_maze(ax: Axes, maze) -> None:
    """Wall cells as squares, in D4RL's qpos coordinates (plotted as (y, x))."""
    walls = _walls(maze)
    for i, j in np.argwhere(walls):
        lo_x, lo_y = i + WALL_OFFSET - 0.5, j + WALL_OFFSET - 0.5
        ax.add_patch(Rectangle((lo_y, lo_x), 1.0, 1.0, facecolor="0.35", edgecolor="0.25"))
    w, h = walls.shape
    ax.set_xlim(WALL_OFFSET - 0.5, h + WALL_OFFSET - 0.5)
    ax.set_ylim(w + WALL_OFFSET - 0.5, WALL_OFFSET - 0.5)  # row 0 at the top
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def draw_rollout(ax: Axes, maze, xy: np.ndarray, goal: np.ndarray | None = None,
                 title: str | None = None) -> None:
    """xy: [T, 2] positions (x, y); waypoints coloured blue (t = 0) -> red (t = T-1)."""
    xy = np.asarray(xy)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be [T, 2], got shape {xy.shape}")
    draw_maze(ax, maze)
    t = np.linspace(0.0, 1.0, len(xy))
    ax.plot(xy[:, 1], xy[:, 0], color="0.6", linewidth=0.8, zorder=1)
    ax.scatter(xy[:, 1], xy[:, 0], c=t, cmap=TIME_CMAP, s=12, zorder=2)
    if goal is not None:
        goal = np.asarray(goal)
        ax.scatter([goal[1]], [goal[0]], marker="*", s=220, c="gold", edgecolors="k", zorder=3)
    if title:
        ax.set_title(title)


def plot_planned_vs_executed(maze, planned: np.ndarray, executed: np.ndarray,
                             goal: np.ndarray | None = None) -> Figure:
    """planned: [H, 2], executed: [T, 2] -> a figure with the two side by side."""
    fig = Figure(figsize=(8, 4))
    left, right = fig.subplots(1, 2)
    draw_rollout(left, maze, planned, goal, "planned")
    draw_rollout(right, maze, executed, goal, "executed")
    fig.tight_layout()
    return fig


def plot_rollouts(maze, xys: Sequence[np.ndarray], goals: Sequence[np.ndarray] | None = None,
                  titles: Sequence[str] | None = None, cols: int = 4) -> Figure:
    """A grid of rollouts, each xy: [T, 2] (e.g. trajectories.observations[i, :, :2])."""
    n = len(xys)
    rows = -(-n // cols)
    fig = Figure(figsize=(3 * min(n, cols), 3 * rows))
    axes = np.atleast_1d(fig.subplots(rows, min(n, cols), squeeze=False)).ravel()
    for k, ax in enumerate(axes):
        if k >= n:
            ax.set_axis_off()
            continue
        draw_rollout(ax, maze, xys[k], None if goals is None else goals[k],
                     None if titles is None else titles[k])
    fig.tight_layout()
    return fig


def plot_score_bars(scores: Mapping[str, tuple[float, float]], title: str = "",
                    ylabel: str = "normalised score") -> Figure:
    """scores: label -> (mean, standard error), one bar each with error bars."""
    labels = list(scores)
    means = np.array([scores[k][0] for k in labels], float)
    errs = np.array([scores[k][1] for k in labels], float)
    fig = Figure(figsize=(max(4.0, 0.9 * len(labels) + 1.5), 3.5))
    ax = fig.subplots()
    ax.bar(np.arange(len(labels)), means, yerr=errs, capsize=4, color="tab:blue")
    ax.set_xticks(np.arange(len(labels)), labels, rotation=30, ha="right")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig
