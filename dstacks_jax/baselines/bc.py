"""Behaviour cloning and a random policy: the reference points a Decision Stack must beat.

BC is an MLP a = f(o, G) fitted by mean squared error on the dataset's (observation, goal, action)
triples, all in the stack's model units (the same `DataNormalizers`), so BC and the stack see the
same inputs. The goal G is, per `BCConfig.goal_source`:
  "dataset"   the dataset's per-step goal (Maze2D: the cell the scripted controller pursued);
  "hindsight" the goal dims of an observation up to `hindsight_horizon` steps later in the same
              episode (relabelling, as the stack's "hindsight" goal kind);
  "none"      no goal (plain BC, D4RL's baseline).
At evaluation the env's goal (Maze2D's target, env coordinates) is normalised with the
observation normaliser's goal dims, as `DecisionStack` does.

    data = make_bc_data(train_episodes, normalizers, "dataset")
    result = train_bc(data, BCConfig(), key, seconds=60.0)
    policy = bc_policy(result.params, BCConfig(), normalizers, data.goal_source)
    envs.evaluate(policy, env, 32, key)
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.normalizers import DataNormalizers
from dstacks_jax.envs.evaluate import Policy
from dstacks_jax.nets.mlp import ACTIVATIONS, MLP

GOAL_SOURCES = ("dataset", "hindsight", "none")


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Network and optimiser of the BC baseline (all static: they shape the compiled step)."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    learning_rate: float = 1e-3
    batch_size: int = 256
    steps_per_call: int = 100  # optimiser steps fused in one jitted lax.scan
    hindsight_horizon: int = 64  # goal_source="hindsight": relabel with o_{t+k}, k < horizon


def validate_bc_config(cfg: BCConfig) -> BCConfig:
    """Raises ValueError naming the offending field."""
    if not cfg.hidden_sizes or any(int(h) < 1 for h in cfg.hidden_sizes):
        raise ValueError(f"BCConfig.hidden_sizes must be positive ints, got {cfg.hidden_sizes}")
    if cfg.activation not in ACTIVATIONS:
        raise ValueError(f"BCConfig.activation must be one of {sorted(ACTIVATIONS)}, "
                         f"got {cfg.activation!r}")
    for name in ("batch_size", "steps_per_call", "hindsight_horizon"):
        if int(getattr(cfg, name)) < 1:
            raise ValueError(f"BCConfig.{name} must be >= 1, got {getattr(cfg, name)}")
    if not cfg.learning_rate > 0.0:
        raise ValueError(f"BCConfig.learning_rate must be > 0, got {cfg.learning_rate}")
    return cfg


@flax.struct.dataclass
class BCData:
    """Flat training rows in model units (on device).

    observations: [N, obs_dim] normalised; actions: [N, act_dim] normalised;
    goals: [N, goal_dim] normalised dataset goals ([N, 0] unless goal_source == "dataset");
    last_row: [N] int32, the last row of each row's episode (hindsight relabelling bound);
    goal_source, goal_obs_dims (static).
    """

    observations: jax.Array
    actions: jax.Array
    goals: jax.Array
    last_row: jax.Array
    goal_source: str = flax.struct.field(pytree_node=False, default="none")
    goal_obs_dims: tuple[int, ...] = flax.struct.field(pytree_node=False, default=())

    @property
    def goal_dim(self) -> int:
        return 0 if self.goal_source == "none" else len(self.goal_obs_dims)


class BCResult(NamedTuple):
    """params: the MLP's parameters; steps: optimiser steps taken; wall_time_s: training time
    including compilation; losses: [steps // steps_per_call] mean loss of each call."""

    params: dict
    steps: int
    wall_time_s: float
    losses: np.ndarray


def make_bc_data(episodes: Episodes, normalizers: DataNormalizers, goal_source: str = "dataset",
                 goal_obs_dims: tuple[int, ...] | None = None) -> BCData:
    """Normalises `episodes` with `normalizers` into BC rows.

    goal_obs_dims: the observation dims a goal corresponds to (default: normalizers.goal_obs_dims);
    required unless goal_source == "none".
    """
    dims = _goal_dims(goal_source, goal_obs_dims, normalizers)
    if goal_source == "dataset" and episodes.goals is None:
        raise ValueError("goal_source='dataset' but the episodes have no goals; use 'hindsight'")
    obs = np.asarray(normalizers.observations.normalize(episodes.observations), np.float32)
    act = np.asarray(normalizers.actions.normalize(episodes.actions), np.float32)
    if goal_source == "dataset":
        goal_norm = normalizers.observations.select_dims(dims)
        goals = np.asarray(goal_norm.normalize(episodes.goals), np.float32)
        if goals.shape[1] != len(dims):
            raise ValueError(f"episodes.goals has {goals.shape[1]} dims but goal_obs_dims={dims}")
    else:
        goals = np.zeros((episodes.num_steps, 0), np.float32)
    last = np.repeat(episodes.episode_starts + episodes.episode_lengths - 1,
                     episodes.episode_lengths)
    return BCData(observations=jnp.asarray(obs), actions=jnp.asarray(act),
                  goals=jnp.asarray(goals), last_row=jnp.asarray(last, jnp.int32),
                  goal_source=goal_source, goal_obs_dims=dims)


def _goal_dims(goal_source: str, goal_obs_dims: tuple[int, ...] | None,
               normalizers: DataNormalizers) -> tuple[int, ...]:
    """The goal's observation dims (given, else the normalizers'); checks the goal source."""
    if goal_source not in GOAL_SOURCES:
        raise ValueError(f"goal_source must be one of {GOAL_SOURCES}, got {goal_source!r}")
    dims = tuple(goal_obs_dims if goal_obs_dims is not None else normalizers.goal_obs_dims or ())
    if goal_source != "none" and not dims:
        raise ValueError(f"goal_source={goal_source!r} needs goal_obs_dims (e.g. (0, 1) for "
                         "Maze2D's x, y); got none on the call or the normalizers")
    return dims


def _network(cfg: BCConfig, act_dim: int) -> MLP:
    return MLP(hidden_sizes=tuple(int(h) for h in cfg.hidden_sizes), out_dim=act_dim,
               activation=cfg.activation)


def _inputs(observations: jax.Array, goals: jax.Array) -> jax.Array:
    """observations: [..., obs_dim], goals: [..., goal_dim] -> [..., obs_dim + goal_dim]."""
    return jnp.concatenate([observations, goals], axis=-1)


def _sample(data: BCData, key: jax.Array, batch_size: int, horizon: int):
    """(observations [B, obs_dim], goals [B, goal_dim], actions [B, act_dim])."""
    row_key, offset_key = jax.random.split(key)
    rows = jax.random.randint(row_key, (batch_size,), 0, data.observations.shape[0])
    if data.goal_source == "hindsight":
        # A uniform offset k in [0, horizon), cut at the episode's end: a goal the data reaches.
        offsets = jax.random.randint(offset_key, (batch_size,), 0, horizon)
        future = jnp.minimum(rows + offsets, data.last_row[rows])
        goals = data.observations[future][:, np.asarray(data.goal_obs_dims)]
    else:
        goals = data.goals[rows]
    return data.observations[rows], goals, data.actions[rows]


def init_bc(cfg: BCConfig, data: BCData, key: jax.Array) -> dict:
    """Parameters of the BC MLP for `data`'s sizes."""
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    dummy = jnp.zeros((1, obs_dim + data.goal_dim))
    return _network(cfg, act_dim).init(key, dummy)


def make_bc_update(cfg: BCConfig, data: BCData):
    """update(params, opt_state, key) -> (params, opt_state, mean loss) over steps_per_call steps.

    Jitted; `data` is an argument of the compiled function, not a baked-in constant.
    """
    net = _network(cfg, int(data.actions.shape[1]))
    optimizer = optax.adam(cfg.learning_rate)

    def loss_fn(params, obs, goals, actions):
        pred = net.apply(params, _inputs(obs, goals))
        return jnp.mean(jnp.square(pred - actions))

    def one_step(carry, i, data, key):
        params, opt_state = carry
        obs, goals, actions = _sample(data, jax.random.fold_in(key, i), cfg.batch_size,
                                      cfg.hindsight_horizon)
        loss, grads = jax.value_and_grad(loss_fn)(params, obs, goals, actions)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    @jax.jit
    def update(params, opt_state, data, key):
        (params, opt_state), losses = jax.lax.scan(
            lambda c, i: one_step(c, i, data, key), (params, opt_state),
            jnp.arange(cfg.steps_per_call))
        return params, opt_state, jnp.mean(losses)

    return optimizer, update


def train_bc(data: BCData, cfg: BCConfig, key: jax.Array, *, steps: int | None = None,
             seconds: float | None = None) -> BCResult:
    """Fits the BC MLP for `steps` optimiser steps or until `seconds` of wall time have passed
    (compilation included), whichever comes first; at least one of them must be given.

    Steps run in fused calls of `cfg.steps_per_call`, so the step count is a multiple of it; the
    first call always runs, and a time budget may be overrun by at most one call.
    """
    validate_bc_config(cfg)
    if steps is None and seconds is None:
        raise ValueError("train_bc needs steps or seconds (got neither)")
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if seconds is not None and not seconds > 0.0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    start = time.perf_counter()
    init_key, train_key = jax.random.split(key)
    params = init_bc(cfg, data, init_key)
    optimizer, update = make_bc_update(cfg, data)
    opt_state = optimizer.init(params)
    done, losses = 0, []
    while True:
        if steps is not None and done >= steps:
            break
        if seconds is not None and done > 0 and time.perf_counter() - start >= seconds:
            break
        params, opt_state, loss = update(params, opt_state, data,
                                         jax.random.fold_in(train_key, done))
        losses.append(float(loss))  # blocks: the time check above sees finished work
        done += cfg.steps_per_call
    return BCResult(params=params, steps=done, wall_time_s=time.perf_counter() - start,
                    losses=np.asarray(losses, np.float32))


def bc_policy(params: dict, cfg: BCConfig, normalizers: DataNormalizers, goal_source: str,
              goal_obs_dims: tuple[int, ...] | None = None) -> Policy:
    """The fitted MLP as an `envs.Policy` (stateless; the env goal is in env coordinates)."""
    dims = _goal_dims(goal_source, goal_obs_dims, normalizers)
    act_dim = _feature_size(normalizers.actions)
    net = _network(cfg, act_dim)

    def init(observation, goal, key):
        del observation, goal, key
        return jnp.zeros((), jnp.int32)

    def act(state, observation, goal, key, previous_reward):
        del key, previous_reward
        obs = normalizers.observations.normalize(jnp.asarray(observation, jnp.float32))
        if goal_source == "none":
            g = jnp.zeros((0,), jnp.float32)
        else:
            g = normalizers.observations.select_dims(dims).normalize(
                jnp.asarray(goal, jnp.float32)[:len(dims)])
        action = net.apply(params, _inputs(obs[None], g[None]))[0]
        return normalizers.actions.unnormalize(jnp.clip(action, -1.0, 1.0)), state + 1

    return Policy(init=init, act=act)


def _feature_size(normalizer) -> int:
    """Number of dimensions a per-dimension normaliser was fitted on."""
    leaf = jax.tree_util.tree_leaves(normalizer)[0]
    return int(leaf.shape[-1])


def random_policy(act_dim: int, low: float | jax.Array = -1.0,
                  high: float | jax.Array = 1.0) -> Policy:
    """Uniform actions in [low, high] ([act_dim] bounds or scalars), fresh from each step's key."""
    if act_dim < 1:
        raise ValueError(f"act_dim must be >= 1, got {act_dim}")
    low = jnp.broadcast_to(jnp.asarray(low, jnp.float32), (act_dim,))
    high = jnp.broadcast_to(jnp.asarray(high, jnp.float32), (act_dim,))
    if bool(jnp.any(high < low)):
        raise ValueError(f"random_policy: high must be >= low, got low={low}, high={high}")

    def init(observation, goal, key):
        del observation, goal, key
        return jnp.zeros((), jnp.int32)

    def act(state, observation, goal, key, previous_reward):
        del observation, goal, previous_reward
        return jax.random.uniform(key, (act_dim,), minval=low, maxval=high), state + 1

    return Policy(init=init, act=act)
