"""Decision Transformer (Chen et al. 2021), pure-functional, registered as "dt".

A GPT over the interleaved tokens (R_1, s_1, a_1, ..., R_K, s_K, a_K) of the last K steps,
where R_t is the undiscounted return-to-go divided by `return_scale`. Each token is a linear
embedding of its modality plus a learned embedding of the episode timestep (no other position
embedding), then a LayerNorm; causal self-attention, so the action predicted from the hidden
state of s_t sees R_{<=t}, s_{<=t} and a_{<t} only; tanh action head; MSE on the dataset
actions. Training windows are K consecutive steps from a uniform row, cut at the episode end
(the cut positions are masked out of attention and loss).

At evaluation the Policy keeps a rolling context of the last K (R, s, a, t): it starts from the
target return and subtracts each observed reward (scaled) from the return-to-go. Target: the
config's `target_return` (raw return units), else target_return_scale x the highest episode
return in the training data. Hyper-parameters: `recipes.DT`.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from dstacks_jax.baselines import recipes
from dstacks_jax.baselines.method import (MethodData, MethodSpec, OfflineMethod, check_fields,
                                          register)
from dstacks_jax.configs import ConfigError
from dstacks_jax.data.episodes import Episodes
from dstacks_jax.envs.evaluate import Policy
from dstacks_jax.nets.layer_norm import LayerNorm
from dstacks_jax.nets.transformer import TransformerBlock

@recipes.recipe_config(recipes.DT)
class DTConfig:
    context_length: int
    hidden: int
    num_layers: int
    num_heads: int
    dropout: float
    learning_rate: float
    weight_decay: float
    warmup_steps: int
    grad_clip: float
    batch_size: int
    steps_per_call: int
    return_scale: float
    target_return: float  # raw return; 0: from the data (module doc)
    target_return_scale: float
    max_timestep: int  # timestep table size; 0: the longest episode / env


def validate_dt(cfg: DTConfig) -> DTConfig:
    check_fields(cfg, at_least_one=("context_length", "hidden", "num_layers", "num_heads",
                                    "batch_size", "steps_per_call"))
    if cfg.hidden % cfg.num_heads:
        raise ConfigError(f"method_config.hidden={cfg.hidden} must be divisible by "
                          f"num_heads={cfg.num_heads}")
    if not 0.0 <= cfg.dropout < 1.0:
        raise ConfigError(f"method_config.dropout must be in [0, 1), got {cfg.dropout}")
    check_fields(cfg, positive=("learning_rate", "return_scale", "target_return_scale"),
                 non_negative=("weight_decay", "grad_clip", "warmup_steps", "max_timestep",
                               "target_return"))
    return cfg


class DecisionTransformerNet(nn.Module):
    """returns_to_go: [B, K] (scaled), observations: [B, K, obs_dim] (normalised),
    actions: [B, K, act_dim], timesteps: [B, K] int, valid: [B, K] bool (a prefix)
    -> predicted actions [B, K, act_dim] in [-1, 1], position t read from s_t's token."""

    act_dim: int
    hidden: int
    num_layers: int
    num_heads: int
    dropout: float
    max_timestep: int

    @nn.compact
    def __call__(self, returns_to_go, observations, actions, timesteps, valid,
                 deterministic: bool = True):
        batch, k = timesteps.shape
        t_emb = nn.Embed(self.max_timestep, self.hidden, name="timestep_embedding")(
            jnp.clip(timesteps, 0, self.max_timestep - 1))
        r = nn.Dense(self.hidden, name="return_embedding")(returns_to_go[..., None])
        s = nn.Dense(self.hidden, name="observation_embedding")(observations)
        a = nn.Dense(self.hidden, name="action_embedding")(actions)
        tokens = jnp.stack([r + t_emb, s + t_emb, a + t_emb], axis=2)  # [B, K, 3, H]
        h = LayerNorm(name="embedding_norm")(tokens.reshape(batch, 3 * k, self.hidden))
        h = nn.Dropout(self.dropout)(h, deterministic=deterministic)
        key_valid = jnp.repeat(valid, 3, axis=1)  # [B, 3K]
        causal = jnp.tril(jnp.ones((3 * k, 3 * k), bool))
        mask = causal[None, None] & key_valid[:, None, None, :]  # [B, 1, 3K, 3K]
        for _ in range(self.num_layers):
            h = TransformerBlock(self.hidden, self.num_heads, 4 * self.hidden, self.dropout)(
                h, mask, None, deterministic)
        h = LayerNorm(name="final_norm")(h).reshape(batch, k, 3, self.hidden)
        return jnp.tanh(nn.Dense(self.act_dim, name="action_head")(h[:, :, 1]))


@flax.struct.dataclass
class DTTable:
    """Per-row device arrays: observations [N, obs_dim] normalised, actions [N, act_dim],
    returns_to_go [N] scaled, timesteps [N] int32, last_row [N] int32."""

    observations: jax.Array
    actions: jax.Array
    returns_to_go: jax.Array
    timesteps: jax.Array
    last_row: jax.Array


class DTBatch(NamedTuple):
    returns_to_go: jax.Array  # [B, K]
    observations: jax.Array  # [B, K, obs_dim]
    actions: jax.Array  # [B, K, act_dim]
    timesteps: jax.Array  # [B, K]
    valid: jax.Array  # [B, K] bool


def returns_to_go(episodes: Episodes) -> np.ndarray:
    """[N] undiscounted sum of the rewards from each step to its episode's end."""
    rewards = np.asarray(episodes.rewards, np.float64)
    out = np.empty_like(rewards)
    for start, length in zip(episodes.episode_starts, episodes.episode_lengths):
        out[start:start + length] = np.cumsum(rewards[start:start + length][::-1])[::-1]
    return out


def episode_returns(episodes: Episodes) -> np.ndarray:
    return np.add.reduceat(np.asarray(episodes.rewards, np.float64), episodes.episode_starts)


def make_dt_table(episodes: Episodes, normalizers, return_scale: float) -> DTTable:
    timesteps = np.arange(episodes.num_steps) - np.repeat(episodes.episode_starts,
                                                          episodes.episode_lengths)
    last = np.repeat(episodes.episode_starts + episodes.episode_lengths - 1,
                     episodes.episode_lengths)
    obs = normalizers.observations.normalize(episodes.observations)
    return DTTable(observations=jnp.asarray(obs, jnp.float32),
                   actions=jnp.asarray(episodes.actions, jnp.float32),
                   returns_to_go=jnp.asarray(returns_to_go(episodes) / return_scale, jnp.float32),
                   timesteps=jnp.asarray(timesteps, jnp.int32),
                   last_row=jnp.asarray(last, jnp.int32))


def sample_dt_batch(table: DTTable, key: jax.Array, batch_size: int, k: int) -> DTBatch:
    """K-step windows from uniform rows; steps past the episode end are zeroed, valid False."""
    n = table.observations.shape[0]
    start = jax.random.randint(key, (batch_size,), 0, n)
    idx = start[:, None] + jnp.arange(k)[None]  # [B, K]
    valid = idx <= table.last_row[start][:, None]
    idx = jnp.minimum(idx, n - 1)
    zero = lambda x: jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - 2)), x, 0)
    return DTBatch(returns_to_go=zero(table.returns_to_go[idx]),
                   observations=zero(table.observations[idx]), actions=zero(table.actions[idx]),
                   timesteps=zero(table.timesteps[idx]), valid=valid)


@flax.struct.dataclass
class DTState:
    params: dict
    opt_state: tuple
    step: jax.Array  # int32 optimiser steps (the warmup schedule's clock is in opt_state)


class DTPolicyState(NamedTuple):
    """The rolling context: the first min(t, K) rows hold the last steps, oldest first.
    returns_to_go: [K] (scaled); observations: [K, obs_dim] normalised; actions: [K, act_dim];
    timesteps: [K]; t: [] steps taken; last_return: [] the return-to-go of the last step."""

    returns_to_go: jax.Array
    observations: jax.Array
    actions: jax.Array
    timesteps: jax.Array
    t: jax.Array
    last_return: jax.Array


def target_return_of(cfg: DTConfig, episodes: Episodes) -> float:
    """The raw target return (see the module docstring)."""
    if cfg.target_return > 0:
        return float(cfg.target_return)
    return float(cfg.target_return_scale * episode_returns(episodes).max())


def make_dt(cfg: DTConfig, data: MethodData) -> OfflineMethod:
    validate_dt(cfg)
    k = cfg.context_length
    episodes = data.train
    act_dim, obs_dim = episodes.act_dim, episodes.obs_dim
    max_timestep = cfg.max_timestep or int(max(data.episode_length,
                                               int(episodes.episode_lengths.max())))
    net = DecisionTransformerNet(act_dim=act_dim, hidden=cfg.hidden, num_layers=cfg.num_layers,
                                 num_heads=cfg.num_heads, dropout=cfg.dropout,
                                 max_timestep=max_timestep)
    table = make_dt_table(episodes, data.normalizers, cfg.return_scale)
    target = target_return_of(cfg, episodes) / cfg.return_scale
    # DT's schedule: lr * min((step + 1) / warmup, 1), then constant.
    warmup = max(cfg.warmup_steps, 1)
    schedule = lambda count: cfg.learning_rate * jnp.minimum((count + 1.0) / warmup, 1.0)
    adamw = optax.adamw(schedule, weight_decay=cfg.weight_decay)
    optimizer = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adamw) \
        if cfg.grad_clip > 0 else adamw

    def init(key: jax.Array) -> DTState:
        params = net.init(key, jnp.zeros((1, k)), jnp.zeros((1, k, obs_dim)),
                          jnp.zeros((1, k, act_dim)), jnp.zeros((1, k), jnp.int32),
                          jnp.ones((1, k), bool))
        return DTState(params=params, opt_state=optimizer.init(params),
                       step=jnp.zeros((), jnp.int32))

    def loss_fn(params, batch: DTBatch, key):
        pred = net.apply(params, batch.returns_to_go, batch.observations, batch.actions,
                         batch.timesteps, batch.valid, deterministic=False,
                         rngs={"dropout": key})
        err = jnp.mean(jnp.square(pred - batch.actions), axis=-1)  # [B, K]
        weight = batch.valid.astype(jnp.float32)
        return jnp.sum(err * weight) / jnp.maximum(jnp.sum(weight), 1.0)

    def one_step(state: DTState, key: jax.Array, table: DTTable):
        k_batch, k_drop = jax.random.split(key)
        batch = sample_dt_batch(table, k_batch, cfg.batch_size, k)
        loss, grads = jax.value_and_grad(loss_fn)(state.params, batch, k_drop)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return DTState(params=optax.apply_updates(state.params, updates), opt_state=opt_state,
                       step=state.step + 1), {"action/loss": loss}

    @jax.jit
    def scanned(state: DTState, key: jax.Array, table: DTTable):
        def body(s, i):
            return one_step(s, jax.random.fold_in(key, i), table)

        state, metrics = jax.lax.scan(body, state, jnp.arange(cfg.steps_per_call))
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def train_steps(state: DTState, key: jax.Array):
        return scanned(state, key, table)

    def policy(state: DTState) -> Policy:
        return dt_policy(net, state.params, data.normalizers, k, target, cfg.return_scale)

    return OfflineMethod(init=init, train_steps=train_steps, policy=policy,
                         derived={"target_return_raw": target * cfg.return_scale})


def dt_policy(net: DecisionTransformerNet, params: dict, normalizers, k: int,
              target: float, return_scale: float) -> Policy:
    """The rolling-context policy; `target` is the initial return-to-go in scaled units."""
    act_dim = net.act_dim

    def init(observation, goal, key):
        del goal, key
        obs_dim = observation.shape[-1]
        return DTPolicyState(returns_to_go=jnp.zeros((k,)), observations=jnp.zeros((k, obs_dim)),
                             actions=jnp.zeros((k, act_dim)),
                             timesteps=jnp.zeros((k,), jnp.int32),
                             t=jnp.zeros((), jnp.int32), last_return=jnp.asarray(target))

    def act(state: DTPolicyState, observation, goal, key, previous_reward):
        del goal, key
        rtg = jnp.where(state.t == 0, target, state.last_return - previous_reward / return_scale)
        full = state.t >= k
        shift = lambda x: jnp.where(full, jnp.roll(x, -1, axis=0), x)
        pos = jnp.minimum(state.t, k - 1)
        obs = normalizers.observations.normalize(jnp.asarray(observation, jnp.float32))
        ctx = DTPolicyState(
            returns_to_go=shift(state.returns_to_go).at[pos].set(rtg),
            observations=shift(state.observations).at[pos].set(obs),
            actions=shift(state.actions).at[pos].set(0.0),
            timesteps=shift(state.timesteps).at[pos].set(state.t),
            t=state.t + 1, last_return=rtg)
        valid = jnp.arange(k) <= pos
        pred = net.apply(params, ctx.returns_to_go[None], ctx.observations[None],
                         ctx.actions[None], ctx.timesteps[None], valid[None])[0, pos]
        return pred, ctx._replace(actions=ctx.actions.at[pos].set(pred))

    return Policy(init=init, act=act)


SPEC = register(MethodSpec(name="dt", config_type=DTConfig, make_method=make_dt))
