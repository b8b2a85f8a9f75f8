"""Tiny configurations and synthetic data for tests, smoke runs and CPU benchmark checks."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np

from dstacks_jax.configs import (DiffusionConfig, MLPConfig, ModuleConfig, OptimizerConfig,
                                 StackConfig, TrainConfig, TransformerConfig, UnetConfig)
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.data.windows import WindowedDataset, make_windowed_dataset

TINY_UNET = UnetConfig(dim=16, dim_mults=(1, 2), kernel_size=3)
TINY_DIFFUSION = DiffusionConfig(num_steps=5, cond_dropout=0.25, guidance_weight=1.5,
                                 temperature=0.5, ddim_steps=3)
TINY_TRANSFORMER = TransformerConfig(hidden=16, num_heads=2, num_layers=1, num_decoder_layers=1,
                                     ffn_dim=32, dropout=0.1)
TINY_MLP = MLPConfig(hidden_sizes=(16, 16))


def tiny_module(kind: str, **diffusion_overrides) -> ModuleConfig:
    return ModuleConfig(kind=kind, unet=TINY_UNET,
                        diffusion=dataclasses.replace(TINY_DIFFUSION, **diffusion_overrides),
                        transformer=TINY_TRANSFORMER, mlp=TINY_MLP)


def tiny_stack_config(observation: str = "diffusion", reward: str = "transformer",
                      action: str = "transformer", **overrides) -> StackConfig:
    """obs_dim 3, act_dim 2, return-conditioned, plan of 8 steps, context 3 past + 2 future."""
    fields = dict(obs_dim=3, act_dim=2, goal_dim=1, observation=tiny_module(observation),
                  reward=tiny_module(reward), action=tiny_module(action), obs_horizon=8,
                  obs_history=1, context_history=3, context_future=2)
    fields.update(overrides)
    return StackConfig(**fields)


def tiny_train_config(adam_eps: float = 1e-8, **overrides) -> TrainConfig:
    """adam_eps: equivalence tests raise it so that parameters whose gradient is zero in exact
    arithmetic (e.g. attention key biases) do not turn float noise into +-lr updates."""
    opt = OptimizerConfig(learning_rate=1e-3, adam_eps=adam_eps, ema_decay=0.9, ema_every=2,
                          ema_start=2)
    fields = dict(steps=4, batch_size=4, observation=opt, reward=opt, action=opt, log_every=2,
                  checkpoint_every=2)
    fields.update(overrides)
    return TrainConfig(**fields)


def synthetic_episodes(num_episodes: int = 6, length: int = 20, obs_dim: int = 3,
                       act_dim: int = 2, goal_dim: int = 0, seed: int = 0) -> Episodes:
    """Smooth random-walk episodes with rewards tied to the observations (learnable, not noise)."""
    rng = np.random.default_rng(seed)
    steps = num_episodes * length
    actions = rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32)
    drive = np.tanh(actions @ rng.normal(size=(act_dim, obs_dim)))
    observations = np.cumsum(0.1 * drive, axis=0).astype(np.float32)
    rewards = (observations[:, 0] - 0.1 * np.square(actions).sum(-1)).astype(np.float32)
    timeouts = np.zeros(steps, bool)
    timeouts[length - 1::length] = True
    goals = None
    if goal_dim:
        goals = np.repeat(rng.uniform(-1, 1, (num_episodes, goal_dim)), length, 0).astype(np.float32)
    return Episodes.from_flat(observations, actions, rewards, np.zeros(steps, bool), timeouts,
                              goals=goals, source="synthetic")


def tiny_dataset(cfg: StackConfig, episodes: Episodes | None = None,
                 normalizer: str = "cdf") -> WindowedDataset:
    """A WindowedDataset matching `cfg` (synthetic episodes unless given)."""
    if episodes is None:
        goal_dim = 0 if cfg.goal_kind == "return" else cfg.goal_dim
        episodes = synthetic_episodes(obs_dim=cfg.obs_dim, act_dim=cfg.act_dim, goal_dim=goal_dim)
    goal_dims = None if cfg.goal_kind == "return" else cfg.goal_obs_dims
    normalizers = fit_data_normalizers(episodes, normalizer, num_quantiles=64, reward_scale=2.0,
                                       returns_scale=10.0, goal_obs_dims=goal_dims)
    return make_windowed_dataset(episodes, cfg.window_length, normalizers=normalizers)


def run_python_script(script: str, success_marker: str, timeout_s: int = 600) -> None:
    """Runs `script` in a fresh Python process (it sets its own XLA_FLAGS, e.g. several
    simulated devices, before importing jax; the caller's XLA_FLAGS are dropped) and asserts it
    exited 0 and printed `success_marker`."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            env=env, timeout=timeout_s)
    assert result.returncode == 0, result.stderr[-4000:]
    assert success_marker in result.stdout, result.stdout[-4000:]
