"""stack.ordering: the paper's S, R, A order and its R, S, A ablation (rewards planned first).

What each module's loss reads under each ordering (changing an input it must ignore leaves the
loss bit-for-bit equal under the same key; changing one it reads moves it), the config checks,
checkpoints that predate the option, and a train step + planner step of "rsa" stacks.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dstacks_jax import checkpoints, configs
from dstacks_jax.checkpoints import (CheckpointError, load_checkpoint, load_stack_from_modules,
                                     save_checkpoint)
from dstacks_jax.configs import (ConfigError, StackConfig, UnetConfig, from_dict, to_dict,
                                 validate_stack)
from dstacks_jax.modules import Window, make_module
from dstacks_jax.modules.observation import reward_span
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import tiny_dataset, tiny_stack_config, tiny_train_config
from dstacks_jax.train import init_train_state, make_fused_step


def _config(**fields) -> StackConfig:
    """The tiny stack with one-level U-Nets (less to compile)."""
    cfg = tiny_stack_config(**fields)
    unet = UnetConfig(dim=8, dim_mults=(1,), kernel_size=3)
    return dataclasses.replace(cfg, **{role: dataclasses.replace(getattr(cfg, role), unet=unet)
                                       for role in ("observation", "reward", "action")})


def _window(cfg: StackConfig, key: jax.Array, batch: int = 4) -> Window:
    obs_key, act_key, reward_key = jax.random.split(key, 3)
    length = cfg.window_length
    return Window(
        observations=jax.random.uniform(obs_key, (batch, length, cfg.obs_dim), minval=-1.0),
        actions=jax.random.uniform(act_key, (batch, length, cfg.act_dim), minval=-1.0),
        rewards=jax.random.normal(reward_key, (batch, length)),
        valid=jnp.ones((batch, length), bool), goal=jnp.full((batch, cfg.goal_dim), 0.5))


def _losses(cfg: StackConfig, role: str, windows: list[Window], key: jax.Array) -> list[float]:
    """`role`'s loss on each window under the same key (one compilation: same shapes)."""
    module = make_module(role, cfg)
    params = jax.jit(module.init)(jax.random.PRNGKey(1))
    loss = jax.jit(lambda window: module.loss(params, window, key)[0])
    return [float(loss(window)) for window in windows]


def _with_rewards(window: Window, start: int) -> Window:
    """The window with its rewards from position `start` on replaced."""
    return window.replace(rewards=window.rewards.at[:, start:].add(1.5))


def _with_observations(window: Window, start: int) -> Window:
    """The window with its observations from position `start` on replaced."""
    return window.replace(observations=window.observations.at[:, start:].multiply(-0.5))


# ---------------------------------------------------------------------------------------------
# Configuration


def test_ordering_defaults_to_sra_and_is_validated():
    assert tiny_stack_config().ordering == "sra"
    validate_stack(tiny_stack_config(ordering="rsa"))
    with pytest.raises(ConfigError, match=r"ordering='ars' is not one of \['sra', 'rsa'\]"):
        validate_stack(tiny_stack_config(ordering="ars"))
    with pytest.raises(ConfigError, match="reward.kind='mlp'"):
        validate_stack(tiny_stack_config(reward="mlp", ordering="rsa"))
    with pytest.raises(ConfigError, match="use_reward=True"):
        validate_stack(tiny_stack_config(use_reward=False, ordering="rsa"))
    validate_stack(tiny_stack_config(reward="mlp", ordering="sra"))  # the paper's order takes it
    with pytest.raises(ConfigError, match="ordering must be str"):
        from_dict(StackConfig, {**to_dict(tiny_stack_config()), "ordering": 1}, "stack")


def test_a_config_without_the_option_reads_as_sra():
    written = to_dict(tiny_stack_config(ordering="rsa"))
    assert written["ordering"] == "rsa"
    assert from_dict(StackConfig, written, "stack").ordering == "rsa"
    del written["ordering"]
    assert from_dict(StackConfig, written, "stack").ordering == "sra"


def test_checkpoint_from_before_the_option_loads_as_sra(tmp_path, monkeypatch, key):
    cfg = tiny_stack_config("transformer", "mlp", "mlp")
    stack = DecisionStack(cfg, tiny_dataset(cfg).normalizers)
    train_cfg = tiny_train_config()
    # A writer of before the option: its stack config has no "ordering" field.
    monkeypatch.setattr(checkpoints, "to_dict", lambda c: {
        k: v for k, v in configs.to_dict(c).items()
        if not (isinstance(c, StackConfig) and k == "ordering")})
    save_checkpoint(str(tmp_path), init_train_state(stack, train_cfg, key), stack, train_cfg)
    monkeypatch.undo()
    loaded, _, _, meta = load_checkpoint(str(tmp_path))
    assert "ordering" not in meta["stack"] and loaded.config.ordering == "sra"


@pytest.mark.slow  # two checkpoints written, six read: about 20 s on 2 cores
def test_combined_checkpoints_take_the_observation_modules_ordering(tmp_path, key):
    sra = _config(observation="transformer", reward="transformer", action="mlp")
    normalizers = tiny_dataset(sra).normalizers
    train_cfg = tiny_train_config()
    for cfg in (sra, dataclasses.replace(sra, ordering="rsa")):
        stack = DecisionStack(cfg, normalizers)
        save_checkpoint(str(tmp_path / cfg.ordering), init_train_state(stack, train_cfg, key),
                        stack, train_cfg)
    rsa_dir, sra_dir = str(tmp_path / "rsa"), str(tmp_path / "sra")
    stack, _ = load_stack_from_modules({"observation": rsa_dir, "reward": rsa_dir,
                                        "action": sra_dir})
    assert stack.config.ordering == "rsa"
    with pytest.raises(CheckpointError, match="stack.ordering='sra' differs from 'rsa'"):
        load_stack_from_modules({"observation": rsa_dir, "reward": sra_dir, "action": sra_dir})


# ---------------------------------------------------------------------------------------------
# What the losses read


@pytest.mark.parametrize("kind", ["diffusion", "transformer"])
def test_observation_loss_reads_the_rewards_only_under_rsa(kind, key):
    sra = _config(observation=kind)
    rsa = dataclasses.replace(sra, ordering="rsa")
    window = _window(sra, key)
    # Past the last planned step the action module reads, no reward is known at planning time.
    span = reward_span(rsa)
    assert span < rsa.obs_horizon
    windows = [window, _with_rewards(window, 0), _with_rewards(window, span)]
    base, other_rewards, other_unknown_rewards = _losses(rsa, "observation", windows, key)
    assert other_rewards != base and other_unknown_rewards == base
    base, other_rewards = _losses(sra, "observation", windows[:2], key)
    assert other_rewards == base


@pytest.mark.parametrize("kind", ["transformer", "diffusion"])
def test_reward_loss_reads_planned_observations_only_under_sra(kind, key):
    sra = _config(reward=kind)
    rsa = dataclasses.replace(sra, ordering="rsa")
    window = _window(sra, key)
    # Positions after context_history are after every current position the module trains on:
    # under "rsa" they are the future, which the observation module has not planned yet.
    future = rsa.context_history + 1
    windows = [window, _with_observations(window, future), _with_observations(window, 0)]
    base, other_future, other_history = _losses(rsa, "reward", windows, key)
    assert other_future == base and other_history != base
    base, other_future = _losses(sra, "reward", windows[:2], key)
    assert other_future != base


def test_the_action_module_is_the_same_under_both_orderings(key):
    sra = _config(action="transformer")
    rsa = dataclasses.replace(sra, ordering="rsa")
    window = _window(sra, key)
    assert _losses(sra, "action", [window], key) == _losses(rsa, "action", [window], key)


# ---------------------------------------------------------------------------------------------
# Train and plan


@pytest.mark.slow  # compiles a train step and the planner of a whole stack: 20-35 s on 2 cores
@pytest.mark.parametrize("observation,reward,warm_start_steps", [
    ("diffusion", "transformer", 2),  # warm start: init_state plans rewards, then observations
    ("transformer", "diffusion", 0)])
def test_rsa_stack_trains_and_plans(observation, reward, warm_start_steps, key):
    cfg = _config(observation=observation, reward=reward, action="mlp", ordering="rsa")
    cfg = dataclasses.replace(cfg, observation=dataclasses.replace(
        cfg.observation, diffusion=dataclasses.replace(cfg.observation.diffusion,
                                                       warm_start_steps=warm_start_steps)))
    dataset = tiny_dataset(cfg)
    stack = DecisionStack(cfg, dataset.normalizers)
    train_cfg = tiny_train_config()
    obs, goal = jnp.linspace(-0.2, 0.2, cfg.obs_dim), jnp.asarray([0.5])

    @jax.jit
    def train_then_act(state, key):
        state, metrics = make_fused_step(stack, train_cfg)(state, dataset)
        params = {r: m.params for r, m in state.modules.items()}
        planner = stack.init_state(params, obs, goal, key)
        action, planner = stack.act(params, planner, obs, goal, key, 0.0)
        return metrics, action, planner

    metrics, action, planner = train_then_act(init_train_state(stack, train_cfg, key), key)
    for role in ("observation", "reward", "action"):
        assert np.isfinite(float(metrics[role]["loss"])), role
    assert action.shape == (cfg.act_dim,) and np.all(np.isfinite(np.asarray(action)))
    plan = np.asarray(planner.plan)
    assert plan.shape == (cfg.obs_horizon, cfg.obs_dim) and np.all(np.isfinite(plan))
    # The plan starts at the real current observation (inpainted or the GPT's first token).
    np.testing.assert_allclose(plan[0], np.asarray(dataset.normalizers.observations.normalize(obs)),
                               atol=1e-6)
