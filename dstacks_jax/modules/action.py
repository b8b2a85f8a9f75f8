"""Action module P(a_{0:T} | o_{0:T}, r_{0:T}, G): turns the observation and reward plans into actions.

transformer: encoder over [o_j, r_j, G] per step, causal decoder over past actions.
mlp: inverse dynamics a_j = f(o_j, o_{j+1}, G), no context (Decision Diffuser style).
diffusion: a U-Net over [o, r, a] with observations, rewards and real past actions inpainted.
Without the reward module (`use_reward=False`, the paper's ablation) rewards are left out of the
inputs. `sample` returns the `replan_every` actions starting at the context's current position.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dstacks_jax.configs import StackConfig
from dstacks_jax.generative.autoregressive import autoregressive_sample
from dstacks_jax.modules.base import (Context, Module, Window, dtype_from_name, shift_right,
                                      weighted_mse)
from dstacks_jax.modules.reward import encoder_tokens
from dstacks_jax.modules.sequence_diffusion import make_sequence_diffusion
from dstacks_jax.nets import MLP, EncoderDecoderTransformer


def _inputs(cfg: StackConfig, observations: jax.Array, rewards: jax.Array) -> jax.Array:
    """Per-step observation (and reward) features [B, L, obs_dim (+1)]."""
    if not cfg.use_reward:
        return observations
    return jnp.concatenate([observations, rewards[..., None]], axis=-1)


def _input_dim(cfg: StackConfig) -> int:
    return cfg.obs_dim + (1 if cfg.use_reward else 0)


def _transformer_inputs(cfg: StackConfig, observations: jax.Array, rewards: jax.Array,
                        goal: jax.Array) -> jax.Array:
    """Encoder tokens [B, L, features]: [o_j, (o_{j+1} - o_j), (r_j), G]; the last step's
    transition is 0 (its next observation is outside the window)."""
    features = _inputs(cfg, observations, rewards)
    if cfg.action.transformer.transition_tokens:
        steps = jnp.diff(observations, axis=1)
        steps = jnp.concatenate([steps, jnp.zeros_like(steps[:, :1])], axis=1)
        features = jnp.concatenate([features, steps], axis=-1)
    return encoder_tokens(features, goal)


def _transformer_input_dim(cfg: StackConfig) -> int:
    extra = cfg.obs_dim if cfg.action.transformer.transition_tokens else 0
    return _input_dim(cfg) + extra + cfg.goal_dim


def _actions_from(actions: jax.Array, position: jax.Array, count: int) -> jax.Array:
    """actions [B, L, A] -> [B, count, A] starting at `position` (traced)."""
    return jax.lax.dynamic_slice_in_dim(actions, position, count, axis=1)


def make_action_transformer(cfg: StackConfig) -> Module:
    length, tcfg = cfg.context_length, cfg.action.transformer
    net = EncoderDecoderTransformer(
        out_dim=cfg.act_dim, hidden=tcfg.hidden, num_heads=tcfg.num_heads,
        num_encoder_layers=tcfg.num_layers, num_decoder_layers=tcfg.num_decoder_layers,
        ffn_dim=tcfg.ffn_dim, max_len=length, dropout=tcfg.dropout,
        dtype=dtype_from_name(cfg.action.compute_dtype))

    def init(key):
        return net.init(key, jnp.zeros((1, length, _transformer_input_dim(cfg))),
                        jnp.zeros((1, length, cfg.act_dim)))

    def loss(params, window: Window, key):
        window = window.truncate(length)
        tokens = _transformer_inputs(cfg, window.observations, window.rewards, window.goal)
        out = net.apply(params, tokens, shift_right(window.actions), deterministic=False,
                        rngs={"dropout": key})
        value = weighted_mse(out.astype(jnp.float32), window.actions, window.valid)
        return value, {"mse": value}

    def sample(params, context: Context, key):
        tokens = _transformer_inputs(cfg, context.observations, context.rewards, context.goal)

        def predict(buffer, _):
            return net.apply(params, tokens, shift_right(buffer)).astype(buffer.dtype)

        actions = autoregressive_sample(predict, context.actions, context.position, key,
                                        num_steps=cfg.replan_every)
        return _actions_from(actions, context.position, cfg.replan_every)

    return Module("action", "transformer", init, loss, sample, length)


def make_action_mlp(cfg: StackConfig) -> Module:
    length, mcfg = cfg.context_length, cfg.action.mlp
    net = MLP(hidden_sizes=tuple(mcfg.hidden_sizes), out_dim=cfg.act_dim, activation=mcfg.activation,
              dtype=dtype_from_name(cfg.action.compute_dtype))

    def features(observations, goal):
        """[o_j, o_{j+1}, G] for j = 0..L-2: [B, L-1, 2 obs_dim + goal_dim]."""
        pairs = jnp.concatenate([observations[:, :-1], observations[:, 1:]], axis=-1)
        return encoder_tokens(pairs, goal)

    def init(key):
        return net.init(key, jnp.zeros((1, length - 1, 2 * cfg.obs_dim + cfg.goal_dim)))

    def loss(params, window: Window, key):
        del key
        window = window.truncate(length)
        out = net.apply(params, features(window.observations, window.goal))
        weights = window.valid[:, :-1] & window.valid[:, 1:]
        value = weighted_mse(out.astype(jnp.float32), window.actions[:, :-1], weights)
        return value, {"mse": value}

    def sample(params, context: Context, key):
        del key
        out = net.apply(params, features(context.observations, context.goal))
        return _actions_from(out.astype(context.actions.dtype), context.position, cfg.replan_every)

    return Module("action", "mlp", init, loss, sample, length)


def make_action_diffusion(cfg: StackConfig) -> Module:
    length, in_dim, act_dim = cfg.context_length, _input_dim(cfg), cfg.act_dim
    model = make_sequence_diffusion(cfg.action, in_dim + act_dim, length, cfg.goal_dim)

    def fixed_entries(batch: int, position: jax.Array) -> jax.Array:
        """Observations and rewards everywhere, actions before `position` ([B] or scalar)."""
        past = jnp.arange(length)[None, :] < jnp.reshape(position, (-1, 1))
        past = jnp.broadcast_to(past[..., None], (batch, length, act_dim))
        return jnp.concatenate([jnp.ones((batch, length, in_dim), bool), past], axis=-1)

    def loss(params, window: Window, key):
        window = window.truncate(length)
        batch = window.observations.shape[0]
        position_key, loss_key = jax.random.split(key)
        position = jax.random.randint(position_key, (batch,), 0, cfg.context_history + 1)
        x0 = jnp.concatenate([_inputs(cfg, window.observations, window.rewards), window.actions], -1)
        weights = jnp.broadcast_to(window.valid[..., None], x0.shape)
        return model.loss(params, x0, window.goal, fixed_entries(batch, position), weights, loss_key)

    def sample(params, context: Context, key):
        values = jnp.concatenate(
            [_inputs(cfg, context.observations, context.rewards), context.actions], axis=-1)
        x = model.sample(params, values, fixed_entries(values.shape[0], context.position),
                         context.goal, key, guidance_weight=context.guidance_weight,
                         temperature=context.temperature)
        return _actions_from(x[..., in_dim:], context.position, cfg.replan_every)

    return Module("action", "diffusion", model.init, loss, sample, length)
