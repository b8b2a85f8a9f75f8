"""Plots: maze walls drawn where the physics has them, time colours, files written."""

import numpy as np
import pytest
from matplotlib.patches import Rectangle

from dstacks_jax.envs import make
from dstacks_jax.envs.plots import (
    draw_rollout,
    plot_planned_vs_executed,
    plot_rollouts,
    plot_score_bars,
)


def test_rollout_plot_walls_and_time_colours(tmp_path):
    env = make("maze2d-umaze", physics="cpu")
    xy = np.stack([np.linspace(3.0, 1.0, 20), np.linspace(1.0, 3.0, 20)], axis=1)
    fig = plot_planned_vs_executed(env, xy, xy + 0.05, goal=np.asarray(env.fixed_goal))
    left, right = fig.axes
    walls = [p for p in left.patches if isinstance(p, Rectangle)]
    assert len(walls) == int(env.walls.sum())
    # The wall of cell (2, 1) sits at x in [1.3, 2.3], y in [0.3, 1.3] (plotted as (y, x)).
    corners = {(round(p.get_x(), 3), round(p.get_y(), 3)) for p in walls}
    assert (0.3, 1.3) in corners
    colours = left.collections[0].to_rgba(left.collections[0].get_array())
    assert colours[0][2] > colours[0][0] and colours[-1][0] > colours[-1][2]  # blue -> red
    assert [a.get_title() for a in fig.axes] == ["planned", "executed"]
    path = tmp_path / "rollout.png"
    fig.savefig(path)
    assert path.stat().st_size > 1000


def test_grid_and_score_bars(tmp_path):
    xys = [np.random.default_rng(i).uniform(1, 6, (30, 2)) for i in range(3)]
    fig = plot_rollouts("maze2d-medium", xys, titles=["a", "b", "c"], cols=2)
    assert len(fig.axes) == 4 and not fig.axes[3].axison
    bars = plot_score_bars({"DS": (131.5, 3.0), "DD": (109.8, 4.0)}, title="maze2d")
    heights = [p.get_height() for p in bars.axes[0].patches]
    np.testing.assert_allclose(heights, [131.5, 109.8])
    bars.savefig(tmp_path / "bars.png")
    assert (tmp_path / "bars.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="xy"):
        draw_rollout(fig.axes[0], "umaze", np.zeros((5, 3)))
    with pytest.raises(ValueError, match="maze"):
        plot_rollouts("maze2d-huge", xys)
