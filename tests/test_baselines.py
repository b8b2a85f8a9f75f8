"""Behaviour cloning and random baselines, and the train-time lookup of the comparison."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax.baselines import (BCConfig, bc_policy, make_bc_data, random_policy, train_bc)
from dstacks_jax.baselines.bc import _sample
from dstacks_jax.report import train_seconds
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import fit_data_normalizers

TINY = BCConfig(hidden_sizes=(64, 64), learning_rate=3e-3, batch_size=128, steps_per_call=100,
                hindsight_horizon=5)


def _target_action(obs: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """A goal-reaching controller: steer (x, y) towards the goal, damped by the velocity."""
    return np.clip(2.0 * (goals - obs[..., :2]) - 0.5 * obs[..., 2:], -1.0, 1.0)


def _synthetic_episodes(n: int = 2000, episode_length: int = 50, seed: int = 0) -> Episodes:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, (n, 4)).astype(np.float32)
    goals = np.repeat(rng.uniform(-1.0, 1.0, (n // episode_length, 2)), episode_length, axis=0)
    timeouts = np.zeros(n, bool)
    timeouts[episode_length - 1::episode_length] = True
    return Episodes.from_flat(obs, _target_action(obs, goals), np.zeros(n), np.zeros(n, bool),
                              timeouts, goals=goals.astype(np.float32))


def _normalizers(episodes):
    return fit_data_normalizers(episodes, "gaussian", goal_obs_dims=(0, 1))


def test_bc_learns_a_goal_conditioned_mapping(key):
    episodes = _synthetic_episodes()
    normalizers = _normalizers(episodes)
    data = make_bc_data(episodes, normalizers, "dataset")
    result = train_bc(data, TINY, key, steps=800)
    assert result.steps == 800 and result.losses.shape == (8,)
    assert result.losses[-1] < 0.2 * result.losses[0]

    # Fresh inputs through the env-units Policy: the goal must matter.
    test = _synthetic_episodes(seed=1)
    obs, goals = test.observations[:500], test.goals[:500]
    policy = bc_policy(result.params, TINY, normalizers, "dataset")
    act = jax.jit(jax.vmap(lambda o, g: policy.act(policy.init(o, g, key), o, g, key, 0.0)[0]))
    pred = np.asarray(act(jnp.asarray(obs), jnp.asarray(goals)))
    target = _target_action(obs, goals)
    mse = np.mean((pred - target) ** 2)
    assert mse < 0.1 * np.var(target), (mse, np.var(target))
    swapped = np.asarray(act(jnp.asarray(obs), jnp.asarray(goals[::-1])))
    assert np.mean((swapped - target) ** 2) > 5 * mse


def test_hindsight_goals_stay_in_the_episode_and_the_horizon(key):
    episodes = _synthetic_episodes(n=200, episode_length=10)
    data = make_bc_data(episodes, _normalizers(episodes), "hindsight")
    assert data.goals.shape == (200, 0) and data.goal_dim == 2
    obs, goals, _ = _sample(data, key, 512, horizon=5)
    # Each goal is the (x, y) of a row r' with r <= r' <= min(r + 4, last row of r's episode).
    all_xy = np.asarray(data.observations[:, :2])
    rows = np.array([np.flatnonzero((np.asarray(data.observations) == np.asarray(o)).all(1))[0]
                     for o in obs])
    future = np.array([np.flatnonzero((all_xy == np.asarray(g)).all(1))[0] for g in goals])
    assert np.all(future >= rows) and np.all(future - rows < 5)
    assert np.all(future // 10 == rows // 10)  # same episode
    assert np.any(future > rows)


def test_bc_time_budget_and_input_errors(key):
    episodes = _synthetic_episodes(n=200, episode_length=10)
    normalizers = _normalizers(episodes)
    data = make_bc_data(episodes, normalizers, "none")
    result = train_bc(data, TINY, key, seconds=1e-3)
    assert result.steps == TINY.steps_per_call  # the first call always runs, then time is up
    with pytest.raises(ValueError, match="steps or seconds"):
        train_bc(data, TINY, key)
    with pytest.raises(ValueError, match="goal_source"):
        make_bc_data(episodes, normalizers, "future")
    with pytest.raises(ValueError, match="hidden_sizes"):
        train_bc(data, BCConfig(hidden_sizes=(0,)), key, steps=1)
    no_goals = Episodes.from_flat(episodes.observations, episodes.actions, episodes.rewards,
                                  episodes.terminals, episodes.timeouts)
    with pytest.raises(ValueError, match="no goals"):
        make_bc_data(no_goals, normalizers, "dataset")


@pytest.mark.parametrize("low, high", [(-1.0, 1.0), (np.array([-0.2, 0.0]), np.array([0.3, 2.0]))])
def test_random_policy_stays_in_bounds(key, low, high):
    policy = random_policy(2, low, high)
    keys = jax.random.split(key, 4000)
    state = policy.init(jnp.zeros(4), jnp.zeros(2), key)
    actions, _ = jax.vmap(lambda k: policy.act(state, jnp.zeros(4), jnp.zeros(2), k, 0.0))(keys)
    actions = np.asarray(actions)
    low, high = np.broadcast_to(low, (2,)), np.broadcast_to(high, (2,))
    assert actions.shape == (4000, 2)
    assert np.all(actions >= low) and np.all(actions <= high)
    # Uniform over the box: it reaches near both ends of every dimension.
    span = high - low
    assert np.all(actions.min(0) < low + 0.05 * span) and np.all(actions.max(0) > high - 0.05 * span)
    with pytest.raises(ValueError, match="high must be >= low"):
        random_policy(2, 1.0, -1.0)


def test_baseline_policies_run_in_batched_maze_evaluation(key):
    from dstacks_jax import envs

    episodes = _synthetic_episodes(n=200, episode_length=10)
    normalizers = _normalizers(episodes)
    data = make_bc_data(episodes, normalizers, "dataset")
    result = train_bc(data, TINY, key, steps=100)
    env = envs.make("maze2d-umaze")
    for policy in (bc_policy(result.params, TINY, normalizers, "dataset"), random_policy(2)):
        out = envs.evaluate(policy, env, 3, key, max_steps=5, backend="cpu",
                            return_trajectories=True)
        assert out.returns.shape == (3,) and np.all(out.lengths == 5)
        actions = np.asarray(out.trajectories.actions)
        assert actions.shape == (3, 5, 2) and np.all(np.abs(actions) <= 1.0 + 1e-6)


def test_train_seconds_sources(tmp_path):
    records = [{"step": 100, "steps_per_second": 2.0}, {"step": 300, "steps_per_second": 10.0}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    seconds, source = train_seconds(str(tmp_path))
    assert seconds == pytest.approx(100 / 2.0 + 200 / 10.0) and source.startswith("metrics")
    resumed = [{"step": 100, "steps_per_second": 2.0, "elapsed_s": 40.0},
               {"step": 200, "steps_per_second": 2.0, "elapsed_s": 90.0},
               {"step": 300, "steps_per_second": 5.0, "elapsed_s": 30.0}]  # resumed run
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in resumed))
    assert train_seconds(str(tmp_path)) == (120.0, "metrics.jsonl (elapsed_s)")
    (tmp_path / "train_time.json").write_text(json.dumps({"train_wall_time_s": 12.5}))
    assert train_seconds(str(tmp_path)) == (12.5, "train_time.json")
    with pytest.raises(FileNotFoundError, match="metrics.jsonl"):
        train_seconds(str(tmp_path / "missing"))
