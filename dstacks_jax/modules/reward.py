"""Reward module P(r_{0:T} | o_{0:T}, G): predicts the rewards along an observation plan.

transformer: encoder over [o_j, G] per step, causal decoder over past rewards, sampled
autoregressively from the current position. mlp: r_j = f(o_j, G), no context.
diffusion: a U-Net over [o, r] with the observations and the real past rewards inpainted.

Under ordering "rsa" the module plans first, P(r | o_{<=t}, G): it sees the observations only up
to the current position (zeroed after it, with a flag channel saying which are real), and trains
on a random current position as the planner meets them. The mlp has no context to read the
history through, so configs.validate_stack refuses it under "rsa".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dstacks_jax.configs import StackConfig
from dstacks_jax.generative.autoregressive import autoregressive_sample
from dstacks_jax.modules.base import (Context, Module, Window, dtype_from_name, positions_before,
                                      shift_right, weighted_mse)
from dstacks_jax.modules.sequence_diffusion import make_sequence_diffusion
from dstacks_jax.nets import MLP, EncoderDecoderTransformer


def _broadcast_goal(goal: jax.Array, length: int) -> jax.Array:
    """[B, G] -> [B, L, G]."""
    return jnp.broadcast_to(goal[:, None, :], (goal.shape[0], length, goal.shape[1]))


def encoder_tokens(observations: jax.Array, goal: jax.Array) -> jax.Array:
    """Per-step encoder features [B, L, obs_dim + goal_dim]."""
    return jnp.concatenate([observations, _broadcast_goal(goal, observations.shape[1])], axis=-1)


def observation_features(cfg: StackConfig, observations: jax.Array,
                         position: jax.Array) -> jax.Array:
    """What the module reads of the observations [B, L, obs_dim]: all of them under "sra" (the
    planned ones included); under "rsa" [o_j, 1] at j <= position ([B] or scalar) and [0, 0]
    after it -> [B, L, observation_feature_dim(cfg)]."""
    if cfg.ordering == "sra":
        return observations
    known = jnp.arange(observations.shape[1])[None, :] <= jnp.reshape(position, (-1, 1))
    known = jnp.broadcast_to(known, observations.shape[:2])[..., None]
    return jnp.concatenate([jnp.where(known, observations, 0.0),
                            known.astype(observations.dtype)], axis=-1)


def observation_feature_dim(cfg: StackConfig) -> int:
    return cfg.obs_dim + (1 if cfg.ordering == "rsa" else 0)


def _training_position(cfg: StackConfig, batch: int, key: jax.Array) -> jax.Array:
    """[B] current positions to train on: every one the planner meets (0..context_history)."""
    return jax.random.randint(key, (batch,), 0, cfg.context_history + 1)


def make_reward_transformer(cfg: StackConfig) -> Module:
    length, tcfg = cfg.context_length, cfg.reward.transformer
    net = EncoderDecoderTransformer(
        out_dim=1, hidden=tcfg.hidden, num_heads=tcfg.num_heads,
        num_encoder_layers=tcfg.num_layers, num_decoder_layers=tcfg.num_decoder_layers,
        ffn_dim=tcfg.ffn_dim, max_len=length, dropout=tcfg.dropout,
        dtype=dtype_from_name(cfg.reward.compute_dtype))

    def init(key):
        return net.init(key, jnp.zeros((1, length, observation_feature_dim(cfg) + cfg.goal_dim)),
                        jnp.zeros((1, length, 1)))

    def loss(params, window: Window, key):
        window = window.truncate(length)
        rewards = window.rewards[..., None]
        observations = window.observations
        if cfg.ordering == "rsa":
            position_key, key = jax.random.split(key)
            position = _training_position(cfg, observations.shape[0], position_key)
            observations = observation_features(cfg, observations, position)
        out = net.apply(params, encoder_tokens(observations, window.goal),
                        shift_right(rewards), deterministic=False, rngs={"dropout": key})
        value = weighted_mse(out.astype(jnp.float32), rewards, window.valid)
        return value, {"mse": value}

    def sample(params, context: Context, key):
        observations = observation_features(cfg, context.observations, context.position)
        tokens = encoder_tokens(observations, context.goal)

        def predict(buffer, _):
            return net.apply(params, tokens, shift_right(buffer)).astype(buffer.dtype)

        rewards = autoregressive_sample(predict, context.rewards[..., None], context.position, key,
                                        num_steps=length)
        return rewards[..., 0]

    return Module("reward", "transformer", init, loss, sample, length)


def make_reward_mlp(cfg: StackConfig) -> Module:
    length, mcfg = cfg.context_length, cfg.reward.mlp
    net = MLP(hidden_sizes=tuple(mcfg.hidden_sizes), out_dim=1, activation=mcfg.activation,
              dtype=dtype_from_name(cfg.reward.compute_dtype))

    def init(key):
        return net.init(key, jnp.zeros((1, length, cfg.obs_dim + cfg.goal_dim)))

    def loss(params, window: Window, key):
        del key
        window = window.truncate(length)
        out = net.apply(params, encoder_tokens(window.observations, window.goal))[..., 0]
        value = weighted_mse(out.astype(jnp.float32), window.rewards, window.valid)
        return value, {"mse": value}

    def sample(params, context: Context, key):
        del key
        out = net.apply(params, encoder_tokens(context.observations, context.goal))[..., 0]
        real = positions_before(length, context.position)[None, :]
        return jnp.where(real, context.rewards, out.astype(context.rewards.dtype))

    return Module("reward", "mlp", init, loss, sample, length)


def make_reward_diffusion(cfg: StackConfig) -> Module:
    length, feature_dim = cfg.context_length, observation_feature_dim(cfg)
    model = make_sequence_diffusion(cfg.reward, feature_dim + 1, length, cfg.goal_dim)

    def fixed_entries(batch: int, position: jax.Array) -> jax.Array:
        """Observation features everywhere, rewards before `position` ([B] or scalar)."""
        past = jnp.arange(length)[None, :] < jnp.reshape(position, (-1, 1))
        past = jnp.broadcast_to(past, (batch, length))[..., None]
        obs = jnp.ones((batch, length, feature_dim), bool)
        return jnp.concatenate([obs, past], axis=-1)

    def loss(params, window: Window, key):
        window = window.truncate(length)
        batch = window.observations.shape[0]
        position_key, loss_key = jax.random.split(key)
        position = _training_position(cfg, batch, position_key)
        x0 = jnp.concatenate([observation_features(cfg, window.observations, position),
                              window.rewards[..., None]], axis=-1)
        weights = jnp.broadcast_to(window.valid[..., None], x0.shape)
        return model.loss(params, x0, window.goal, fixed_entries(batch, position), weights, loss_key)

    def sample(params, context: Context, key):
        values = jnp.concatenate(
            [observation_features(cfg, context.observations, context.position),
             context.rewards[..., None]], axis=-1)
        fixed = fixed_entries(values.shape[0], context.position)
        return model.sample(params, values, fixed, context.goal, key,
                            guidance_weight=context.guidance_weight,
                            temperature=context.temperature)[..., -1]

    return Module("reward", "diffusion", model.init, loss, sample, length)
