"""Maze2D: layouts and goals in D4RL's coordinates, walls, rewards, lengths, goal modes."""

import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.envs import Policy, evaluate, make
from dstacks_jax.envs.maze2d import MAZE_LAYOUTS, Maze2D, parse_layout

# MJX compiles take seconds on this CPU; cache them across runs of this file.
jax.config.update("jax_compilation_cache_dir",
                  os.path.join(tempfile.gettempdir(), "dstacks_jax_envs_jit_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

RADIUS = 0.1


def test_layouts_goals_and_sizes():
    # D4RL's fixed goals: the 'G' cell, row index = x, column index = y.
    expected = {"umaze": ((1, 1), 300), "medium": ((6, 6), 600), "large": ((7, 9), 800)}
    for maze, (goal, length) in expected.items():
        env = make(f"maze2d-{maze}")
        np.testing.assert_array_equal(np.asarray(env.fixed_goal), goal)
        assert env.episode_length == length
        assert (env.observation_size, env.action_size, env.goal_size) == (4, 2, 2)
        walls, cells, _ = parse_layout(MAZE_LAYOUTS[maze])
        assert not walls[tuple(cells.T)].any()  # every start cell is open
    walls, cells, goal = parse_layout(MAZE_LAYOUTS["umaze"])
    assert [tuple(c) for c in cells] == [(1, 2), (1, 3), (2, 3), (3, 1), (3, 2), (3, 3), (1, 1)]


def test_bad_layout_and_options_raise():
    with pytest.raises(ValueError, match="unknown tiles"):
        parse_layout(("#X#",))
    with pytest.raises(ValueError, match="maze"):
        Maze2D("tiny")
    with pytest.raises(ValueError, match="reward"):
        make("maze2d-umaze", reward="shaped")


def _push(env, start, force, steps, physics_step, reset_to):
    state = reset_to(jnp.asarray(start, jnp.float32), jnp.zeros(2))
    xs = []
    for _ in range(steps):
        state = physics_step(state, jnp.asarray(force, jnp.float32))
        xs.append(np.asarray(state.obs))
    return np.stack(xs)


@pytest.mark.parametrize("physics", ["cpu", pytest.param("mjx", marks=pytest.mark.slow)])
def test_walls_block_the_ball(physics):
    env = make("maze2d-umaze", physics=physics)
    step, reset_to = jax.jit(env.step), jax.jit(env.reset_to)
    # From the goal cell (1, 1): cell (2, 1) below is a wall whose face is at x = 1.3 in
    # D4RL's qpos coordinates (wall centre 2 - 0.2, half size 0.5), so x stays <= 1.2.
    xs = _push(env, [1.0, 1.0], [1.0, 0.0], 150, step, reset_to)
    # Soft contacts let a fast ball sink a few cm in on impact, then push it back out.
    assert xs[:, 0].max() < 1.2 + 0.06 and abs(xs[-1, 0] - 1.2) < 0.01
    # Pushing along the free corridor (+y) moves on until the wall at column 4.
    ys = _push(env, [1.0, 1.0], [0.0, 1.0], 150, step, reset_to)
    assert ys[:, 1].max() < 3.2 + 0.06 and abs(ys[-1, 1] - 3.2) < 0.01
    # The ball never tunnels into the outer wall at y < 0.3.
    ys = _push(env, [1.0, 1.0], [0.0, -1.0], 150, step, reset_to)
    assert ys[:, 1].min() > 0.4 - 0.06 and abs(ys[-1, 1] - 0.4) < 0.01


def test_sparse_and_dense_rewards_at_goal():
    sparse = make("maze2d-umaze", physics="cpu")
    dense = make("maze2d-umaze", physics="cpu", reward="dense")
    goal = np.asarray(sparse.fixed_goal)
    for offset, want in [(0.0, 1.0), (0.3, 1.0), (0.6, 0.0)]:
        start = jnp.asarray(goal + np.array([0.0, offset]), jnp.float32)
        s = sparse.step(sparse.reset_to(start, jnp.zeros(2)), jnp.zeros(2))
        assert float(s.reward) == want, offset
        d = dense.step(dense.reset_to(start, jnp.zeros(2)), jnp.zeros(2))
        dist = np.linalg.norm(np.asarray(d.obs[:2]) - goal)
        np.testing.assert_allclose(float(d.reward), np.exp(-dist), rtol=1e-5)
        assert float(s.done) == 0.0


def test_reset_starts_and_goal_modes():
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    single = make("maze2d-medium", physics="cpu")
    multi = make("maze2d-medium", physics="cpu", multi_goal=True)
    cells = np.asarray(single.start_cells)

    def near_cell(xy):  # [B, 2] -> every point within the U(-0.1, 0.1) box of a cell
        return np.abs(xy[:, None, :] - cells[None]).max(-1).min(-1) <= 0.1 + 1e-6

    s = jax.vmap(single.reset)(keys)
    m = jax.vmap(multi.reset)(keys)
    assert near_cell(np.asarray(s.obs[:, :2])).all()
    np.testing.assert_array_equal(np.asarray(s.info["goal"]), np.tile([6.0, 6.0], (64, 1)))
    goals = np.asarray(m.info["goal"])
    assert near_cell(goals).all() and len(np.unique(goals.round(3), axis=0)) > 32
    assert len(np.unique(np.asarray(s.obs[:, :2]).round(3), axis=0)) > 32
    assert np.asarray(s.obs[:, 2:]).std() > 0.05  # velocity noise N(0, 0.1^2)


def test_episode_lengths_in_evaluation():
    policy = Policy(init=lambda obs, goal, key: jnp.zeros(()),
                    act=lambda ps, obs, goal, key, previous_reward: (jnp.zeros(2), ps))
    for name, length in [("maze2d-umaze", 300), ("maze2d-large", 800)]:
        res = evaluate(policy, make(name), 2, jax.random.PRNGKey(0), backend="cpu",
                       return_trajectories=True)
        np.testing.assert_array_equal(res.lengths, [length, length])
        assert res.trajectories.observations.shape == (2, length, 4)


def test_goal_reaching_counts_arrival_and_leaving():
    from dstacks_jax.envs.maze2d import goal_reaching

    goal = np.array([3.0, 1.0])
    far, near = np.array([1.0, 1.0]), goal + np.array([0.3, 0.0])
    # episode 0 arrives at step 2 and stays; 1 arrives at step 1 and leaves at step 3;
    # 2 never arrives; 3 arrives only after its length (5 of 6 steps valid): not counted.
    xy = np.array([[far, far, near, near, near, near],
                   [far, near, near, far, near, near],
                   [far, far, far, far, far, far],
                   [far, far, far, far, far, near]])
    stats = goal_reaching(xy, np.tile(goal, (4, 1)), np.array([6, 6, 6, 5]))
    assert stats["first_arrival_step"] == [2, 1, None, None]
    assert stats["left_after_arrival"] == [False, True, False, False]
    assert stats["steps_in_goal"] == [4, 4, 0, 0]
    assert stats["arrived_fraction"] == 0.5
    assert stats["left_fraction"] == 0.5
    assert stats["first_arrival_step_mean"] == 1.5


def test_goal_reaching_without_arrivals_reports_none():
    from dstacks_jax.envs.maze2d import goal_reaching

    stats = goal_reaching(np.zeros((2, 3, 2)), np.full((2, 2), 5.0), np.array([3, 3]))
    assert stats["arrived_fraction"] == 0.0
    assert stats["left_fraction"] is None and stats["first_arrival_step_mean"] is None
