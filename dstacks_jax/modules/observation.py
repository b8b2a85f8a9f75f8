"""Observation module P(o_{1:T} | o_0, G): plans future observations.

diffusion: a U-Net over [o_0..o_{H-1}] with the real history (and optionally the goal at the last
positions) inpainted, classifier-free guidance on G (Decision Diffuser style).
transformer: a GPT that predicts o_{i+1} from o_{<=i} and a goal token, sampled autoregressively.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.configs import StackConfig
from dstacks_jax.generative.autoregressive import autoregressive_sample
from dstacks_jax.modules.base import Context, Module, Window, dtype_from_name, weighted_mse
from dstacks_jax.modules.sequence_diffusion import make_sequence_diffusion
from dstacks_jax.nets import CausalTransformer


def goal_mask(cfg: StackConfig, num_goal_positions: jax.Array | int,
              dims: tuple[int, ...] | None = None) -> jax.Array:
    """[H, obs_dim] bool: `dims` (default the goal dims) of the last `num_goal_positions`
    plan positions."""
    positions = jnp.arange(cfg.obs_horizon) >= cfg.obs_horizon - num_goal_positions
    dims = np.isin(np.arange(cfg.obs_dim), cfg.goal_obs_dims if dims is None else dims)
    return positions[:, None] & dims[None, :]


def _history_mask(batch: int, horizon: int, obs_dim: int, last_known: jax.Array) -> jax.Array:
    """[B, H, obs_dim] bool, True at positions <= last_known ([B] or scalar)."""
    known = jnp.arange(horizon)[None, :] <= jnp.reshape(last_known, (-1, 1))
    return jnp.broadcast_to(known[:, :, None], (batch, horizon, obs_dim))


def make_observation_diffusion(cfg: StackConfig) -> Module:
    horizon, mcfg = cfg.obs_horizon, cfg.observation
    model = make_sequence_diffusion(mcfg, cfg.obs_dim, horizon, cfg.goal_dim)

    def loss(params, window: Window, key):
        window = window.truncate(horizon)
        batch = window.observations.shape[0]
        history_key, loss_key = jax.random.split(key)
        # Train on every history length the planner will meet (fewer past steps early in an episode).
        last_known = jax.random.randint(history_key, (batch,), 0, cfg.obs_history + 1)
        fixed = _history_mask(batch, horizon, cfg.obs_dim, last_known)
        if cfg.goal_inpaint:
            fixed = fixed | goal_mask(cfg, 1)[None]
        discount = mcfg.diffusion.loss_discount ** jnp.arange(horizon, dtype=jnp.float32)
        weights = jnp.broadcast_to((window.valid * discount[None, :])[:, :, None], fixed.shape)
        return model.loss(params, window.observations, window.goal, fixed, weights, loss_key)

    def sample(params, context: Context, key):
        values = context.observations
        batch = values.shape[0]
        fixed = _history_mask(batch, horizon, cfg.obs_dim, context.position)
        if context.obs_inpaint_mask is not None:
            values = jnp.where(fixed, values, context.obs_inpaint_values)
            fixed = fixed | context.obs_inpaint_mask
        return model.sample(params, values, fixed, context.goal, key,
                            previous=context.previous_plan, shift=context.shift,
                            guidance_weight=context.guidance_weight,
                            temperature=context.temperature)

    return Module("observation", "diffusion", model.init, loss, sample, horizon)


def make_observation_transformer(cfg: StackConfig) -> Module:
    horizon, tcfg = cfg.obs_horizon, cfg.observation.transformer
    net = CausalTransformer(out_dim=cfg.obs_dim, hidden=tcfg.hidden, num_layers=tcfg.num_layers,
                            num_heads=tcfg.num_heads, ffn_dim=tcfg.ffn_dim, max_len=horizon,
                            dropout=tcfg.dropout, cond_dim=cfg.goal_dim,
                            dtype=dtype_from_name(cfg.observation.compute_dtype))

    def init(key):
        return net.init(key, jnp.zeros((1, horizon, cfg.obs_dim)), jnp.zeros((1, cfg.goal_dim)))

    def loss(params, window: Window, key):
        window = window.truncate(horizon)
        out = net.apply(params, window.observations, window.goal, deterministic=False,
                        rngs={"dropout": key})
        # Output i predicts observation i + 1; both steps must be real data.
        weights = window.valid[:, 1:] & window.valid[:, :-1]
        value = weighted_mse(out[:, :-1].astype(jnp.float32), window.observations[:, 1:], weights)
        return value, {"mse": value}

    def sample(params, context: Context, key):
        def predict(buffer, _):
            out = net.apply(params, buffer, context.goal).astype(buffer.dtype)
            return jnp.concatenate([buffer[:, :1], out[:, :-1]], axis=1)

        return autoregressive_sample(predict, context.observations, context.position + 1, key,
                                     num_steps=horizon - 1)

    return Module("observation", "transformer", init, loss, sample, horizon)
