"""tools/plan_quality.py: the plan and action statistics of a stack on its dataset's states."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np
import pytest

from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes, tiny_dataset, tiny_stack_config

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "tools"))
import plan_quality as pq  # noqa: E402


def test_statistics_compare_the_plan_and_actions_with_the_data():
    cfg = tiny_stack_config()
    episodes = synthetic_episodes(obs_dim=cfg.obs_dim, act_dim=cfg.act_dim)
    dataset = tiny_dataset(cfg, episodes)
    stack = DecisionStack(cfg, dataset.normalizers)
    params = stack.init_params(jax.random.PRNGKey(0))
    record = pq.plan_quality(stack, params, episodes, 0.5, num_states=5, seed=1)
    assert record["states"] == 5
    for key in ("plan_step", "data_step", "first_step_error", "action_error",
                "oracle_plan_action_error", "mean_action_error"):
        assert np.isfinite(record[key]) and record[key] >= 0.0
    # The data's step size and the mean-action error depend on the data alone: recompute them.
    ends = episodes.episode_starts + episodes.episode_lengths
    rows = np.concatenate([np.arange(s, e - cfg.obs_horizon)
                           for s, e in zip(episodes.episode_starts, ends)])
    rows = np.random.default_rng(1).choice(rows, 5, replace=False)
    expected = np.abs(episodes.actions[rows] - episodes.actions.mean(0)).mean()
    np.testing.assert_allclose(record["mean_action_error"], expected, rtol=1e-6)
    real = np.asarray(stack.normalizers.observations.normalize(
        episodes.observations[rows[0]:rows[0] + cfg.context_history + 1]))
    assert record["data_step"] > 0.0 and np.linalg.norm(np.diff(real, axis=0), axis=-1).mean() > 0


def test_episodes_shorter_than_the_plan_are_an_error():
    cfg = tiny_stack_config()
    episodes = synthetic_episodes(obs_dim=cfg.obs_dim, act_dim=cfg.act_dim, length=cfg.obs_horizon)
    stack = DecisionStack(cfg, tiny_dataset(cfg, episodes).normalizers)
    with pytest.raises(ValueError, match="longer than the plan horizon"):
        pq.plan_quality(stack, stack.init_params(jax.random.PRNGKey(0)), episodes, 0.5)


def test_the_oracle_plan_replaces_the_observation_module_only():
    cfg = tiny_stack_config()
    episodes = synthetic_episodes(obs_dim=cfg.obs_dim, act_dim=cfg.act_dim)
    stack = DecisionStack(cfg, tiny_dataset(cfg, episodes).normalizers)
    params = stack.init_params(jax.random.PRNGKey(0))
    plan = jax.numpy.full((cfg.obs_horizon, cfg.obs_dim), 0.25)
    oracle = pq._with_plan(stack, plan)
    goal = jax.numpy.asarray([0.5])
    state = oracle.init_state(params, episodes.observations[0], goal, jax.random.PRNGKey(1))
    _, state = oracle.act(params, state, episodes.observations[0], goal, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(state.plan), np.asarray(plan))
    assert stack._observation_plan != oracle._observation_plan  # the original is untouched
    _, own = stack.act(params, stack.init_state(params, episodes.observations[0], goal,
                                                jax.random.PRNGKey(1)),
                       episodes.observations[0], goal, jax.random.PRNGKey(2))
    assert not np.allclose(np.asarray(own.plan), np.asarray(plan))


def test_settings_override_config_entries_with_their_types_and_reject_unknown_keys():
    import ml_collections

    config = ml_collections.ConfigDict({"stack": {"observation": {"diffusion": {
        "temperature": 0.1, "warm_start_steps": 4, "use_guidance": True}}}})
    pq.apply_settings(config, ["stack.observation.diffusion.temperature=1.0",
                               "stack.observation.diffusion.warm_start_steps=0",
                               "stack.observation.diffusion.use_guidance=false"])
    diffusion = config.stack.observation.diffusion
    assert (diffusion.temperature, diffusion.warm_start_steps, diffusion.use_guidance) == (
        1.0, 0, False)
    assert isinstance(diffusion.warm_start_steps, int)
    for bad, match in (("stack.observation.diffusion.tempo=1", "no such entry"),
                       ("stack.reward.kind=mlp", "no such entry"),
                       ("stack.observation.diffusion.temperature.d=1", "no such entry"),
                       ("stack.observation.diffusion.use_guidance=maybe", "true or false"),
                       ("stack.observation.diffusion.warm_start_steps=2.5", "an integer"),
                       ("temperature", "KEY=VALUE")):
        with pytest.raises(ValueError, match=match):
            pq.apply_settings(config, [bad])


def test_a_pomdp_stack_is_measured_on_the_observations_its_env_shows(monkeypatch):
    from dstacks_jax.experiment import datasets
    from dstacks_jax.configs import EnvConfig, ExperimentConfig

    full = synthetic_episodes(obs_dim=11, act_dim=3)
    monkeypatch.setattr(datasets, "load_experiment_episodes", lambda data: full)
    pomdp = ExperimentConfig(env=EnvConfig(name="hopper", pomdp="last2_velocity"))
    # Hopper's POMDP hides its last two velocity dims; the stack was trained without them.
    np.testing.assert_array_equal(pq.stack_episodes(pomdp).observations, full.observations[:, :9])
    assert pq.stack_episodes(ExperimentConfig(env=EnvConfig(name="hopper"))) is full
