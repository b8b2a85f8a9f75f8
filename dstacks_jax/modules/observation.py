"""Observation module P(o_{1:T} | o_0, G): plans future observations.

diffusion: a U-Net over [o_0..o_{H-1}] with the real history (and optionally the goal at the last
positions) inpainted, classifier-free guidance on G (Decision Diffuser style).
transformer: a GPT that predicts o_{i+1} from o_{<=i} and a goal token, sampled autoregressively.

Under ordering "rsa" the module is P(o_{1:T} | o_0, r, G): the reward module has already planned
the rewards, and the plan is conditioned on them (the dataset's rewards in training). The diffusion
module carries them as two extra inpainted channels [r_i, known_i] beside the observations (the
guidance stays on G alone); the GPT reads them in its condition token, next to G, so that every
position sees the whole reward plan.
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


def reward_span(cfg: StackConfig) -> int:
    """Plan positions that can carry a known reward under ordering "rsa": the real past ones and
    the reward module's plan up to the last planned step the action module reads."""
    return cfg.obs_history + cfg.context_future + 1


def reward_channels(cfg: StackConfig, rewards: jax.Array, last_known: jax.Array) -> jax.Array:
    """[B, H, 2]: [r_i, 1] at plan positions i <= last_known + context_future (real past rewards,
    then planned ones), [0, 0] after them. rewards: [B, H]; last_known: [B] or scalar, the plan
    position of the current observation."""
    known = (jnp.arange(rewards.shape[1])[None, :]
             <= jnp.reshape(last_known, (-1, 1)) + cfg.context_future)
    known = jnp.broadcast_to(known, rewards.shape)
    return jnp.stack([jnp.where(known, rewards, 0.0), known.astype(rewards.dtype)], axis=-1)


def _uses_rewards(cfg: StackConfig) -> bool:
    return cfg.ordering == "rsa"


def make_observation_diffusion(cfg: StackConfig) -> Module:
    horizon, mcfg, obs_dim = cfg.obs_horizon, cfg.observation, cfg.obs_dim
    extra = 2 if _uses_rewards(cfg) else 0
    model = make_sequence_diffusion(mcfg, obs_dim + extra, horizon, cfg.goal_dim)

    def with_rewards(values, fixed, rewards, last_known):
        """Appends the reward channels (always fixed) under "rsa"; unchanged under "sra"."""
        if not extra:
            return values, fixed
        channels = reward_channels(cfg, rewards, last_known)
        return (jnp.concatenate([values, channels], axis=-1),
                jnp.concatenate([fixed, jnp.ones(channels.shape, bool)], axis=-1))

    def loss(params, window: Window, key):
        window = window.truncate(horizon)
        batch = window.observations.shape[0]
        history_key, loss_key = jax.random.split(key)
        # Train on every history length the planner will meet (fewer past steps early in an episode).
        last_known = jax.random.randint(history_key, (batch,), 0, cfg.obs_history + 1)
        fixed = _history_mask(batch, horizon, cfg.obs_dim, last_known)
        if cfg.goal_inpaint:
            fixed = fixed | goal_mask(cfg, 1)[None]
        x0, fixed = with_rewards(window.observations, fixed, window.rewards, last_known)
        discount = mcfg.diffusion.loss_discount ** jnp.arange(horizon, dtype=jnp.float32)
        weights = jnp.broadcast_to((window.valid * discount[None, :])[:, :, None], fixed.shape)
        return model.loss(params, x0, window.goal, fixed, weights, loss_key)

    def sample(params, context: Context, key):
        values = context.observations
        batch = values.shape[0]
        fixed = _history_mask(batch, horizon, cfg.obs_dim, context.position)
        if context.obs_inpaint_mask is not None:
            values = jnp.where(fixed, values, context.obs_inpaint_values)
            fixed = fixed | context.obs_inpaint_mask
        values, fixed = with_rewards(values, fixed, context.rewards, context.position)
        previous = context.previous_plan
        if previous is not None and extra:
            # The reward channels are inpainted over whatever the warm start puts there.
            previous = jnp.concatenate([previous, jnp.zeros(previous.shape[:2] + (extra,),
                                                            previous.dtype)], axis=-1)
        plan = model.sample(params, values, fixed, context.goal, key, previous=previous,
                            shift=context.shift, guidance_weight=context.guidance_weight,
                            temperature=context.temperature)
        return plan[..., :obs_dim]

    return Module("observation", "diffusion", model.init, loss, sample, horizon)


def make_observation_transformer(cfg: StackConfig) -> Module:
    horizon, tcfg = cfg.obs_horizon, cfg.observation.transformer
    span = reward_span(cfg)
    cond_dim = cfg.goal_dim + (2 * span if _uses_rewards(cfg) else 0)
    net = CausalTransformer(out_dim=cfg.obs_dim, hidden=tcfg.hidden, num_layers=tcfg.num_layers,
                            num_heads=tcfg.num_heads, ffn_dim=tcfg.ffn_dim, max_len=horizon,
                            dropout=tcfg.dropout, cond_dim=cond_dim,
                            dtype=dtype_from_name(cfg.observation.compute_dtype))

    def condition(goal, rewards, last_known):
        """[B, cond_dim]: G, and under "rsa" the reward channels of the first `span` positions
        (every later one is unknown)."""
        if not _uses_rewards(cfg):
            return goal
        channels = reward_channels(cfg, rewards, last_known)[:, :span]
        flat = jnp.reshape(channels, (channels.shape[0], 2 * span)).astype(goal.dtype)
        return jnp.concatenate([goal, flat], axis=-1)

    def init(key):
        return net.init(key, jnp.zeros((1, horizon, cfg.obs_dim)), jnp.zeros((1, cond_dim)))

    def loss(params, window: Window, key):
        window = window.truncate(horizon)
        cond = window.goal
        if _uses_rewards(cfg):
            # Every history length the planner will meet decides how far the reward plan reaches.
            history_key, key = jax.random.split(key)
            last_known = jax.random.randint(history_key, (window.rewards.shape[0],), 0,
                                            cfg.obs_history + 1)
            cond = condition(window.goal, window.rewards, last_known)
        out = net.apply(params, window.observations, cond, deterministic=False,
                        rngs={"dropout": key})
        # Output i predicts observation i + 1; both steps must be real data.
        weights = window.valid[:, 1:] & window.valid[:, :-1]
        value = weighted_mse(out[:, :-1].astype(jnp.float32), window.observations[:, 1:], weights)
        return value, {"mse": value}

    def sample(params, context: Context, key):
        cond = condition(context.goal, context.rewards, context.position)

        def predict(buffer, _):
            out = net.apply(params, buffer, cond).astype(buffer.dtype)
            return jnp.concatenate([buffer[:, :1], out[:, :-1]], axis=1)

        return autoregressive_sample(predict, context.observations, context.position + 1, key,
                                     num_steps=horizon - 1)

    return Module("observation", "transformer", init, loss, sample, horizon)
