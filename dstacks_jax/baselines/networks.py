"""Networks shared by the Q-learning baselines (IQL, CQL): Q ensembles, a value MLP and Gaussian
actors, and the plumbing around them that both methods share: their transition data
(`q_learning_data`), a critic with its target copy, one optimiser step on a loss, the scanned
train_steps and the deterministic evaluation policy.

All networks take the (normalised) observation, with any goal appended, as `x: [..., in_dim]`;
actions are in env units on the [-1, 1] box.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from dstacks_jax.baselines.method import MethodData, check_goal_source
from dstacks_jax.baselines.transitions import (TransitionTable, make_transitions, policy_input,
                                               reward_transform)
from dstacks_jax.envs.evaluate import Policy
from dstacks_jax.nets.mlp import MLP

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class QEnsemble(nn.Module):
    """`num` independent Q(x, a) MLPs. x: [..., in], a: [..., act] -> [num, ...]."""

    hidden_sizes: Sequence[int]
    num: int = 2

    @nn.compact
    def __call__(self, x: jax.Array, a: jax.Array) -> jax.Array:
        ensemble = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num)
        q = ensemble(hidden_sizes=tuple(self.hidden_sizes), out_dim=1)(
            jnp.concatenate([x, a], axis=-1))
        return q[..., 0]


class ValueMLP(nn.Module):
    """V(x). x: [..., in] -> [...]."""

    hidden_sizes: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return MLP(hidden_sizes=tuple(self.hidden_sizes), out_dim=1)(x)[..., 0]


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Sum over the last axis of the diagonal Gaussian log density. [..., d] -> [...]."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - _HALF_LOG_2PI, axis=-1)


class TanhMeanGaussianActor(nn.Module):
    """IQL's actor: N(tanh(mu(x)), exp(log_std)) with a state-independent log std.

    x: [..., in] -> (mean [..., act], log_std [..., act] (one value per action dim))."""

    hidden_sizes: Sequence[int]
    act_dim: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean = jnp.tanh(MLP(hidden_sizes=tuple(self.hidden_sizes), out_dim=self.act_dim)(x))
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
        return mean, jnp.broadcast_to(log_std, mean.shape)


class TanhGaussianActor(nn.Module):
    """SAC's actor: a = tanh(u), u ~ N(mu(x), exp(log_std(x))).

    x: [..., in] -> (mu [..., act], log_std [..., act])."""

    hidden_sizes: Sequence[int]
    act_dim: int
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(hidden_sizes=tuple(self.hidden_sizes), out_dim=2 * self.act_dim)(x)
        mu, log_std = jnp.split(out, 2, axis=-1)
        return mu, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def tanh_gaussian_sample(mu: jax.Array, log_std: jax.Array, key: jax.Array
                         ) -> tuple[jax.Array, jax.Array]:
    """(a = tanh(u) [..., act], log pi(a) [...]) with u ~ N(mu, exp(log_std)), reparameterised;
    the log density includes the tanh change of variables (SAC's stable form)."""
    u = mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
    log_prob = gaussian_log_prob(u, mu, log_std)
    log_prob -= jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return jnp.tanh(u), log_prob


def polyak(target, online, tau: float):
    """target <- (1 - tau) target + tau online, leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


# ---------------------------------------------------------------------------------------------
# Plumbing shared by IQL and CQL


class QLearningData(NamedTuple):
    """What IQL and CQL train on: the transition table, the reward transform of the recipe, the
    action size and the networks' input size (observation + goal)."""

    table: TransitionTable
    transform: Callable[[jax.Array], jax.Array]
    act_dim: int
    in_dim: int


def q_learning_data(data: MethodData, goal_source: str, transform_name: str) -> QLearningData:
    """The transitions of data.train (normalised, goals from `goal_source`) and the reward
    transform `transform_name`; ConfigError for a goal source on return-conditioned data."""
    check_goal_source(goal_source, data)
    table = make_transitions(data.train, data.normalizers, goal_source)
    return QLearningData(table=table, transform=reward_transform(transform_name, data.train),
                         act_dim=data.train.act_dim, in_dim=data.train.obs_dim + table.goal_dim)


def init_critic(critic: QEnsemble, key: jax.Array, in_dim: int, act_dim: int) -> tuple:
    """(params, target params): the critic's initial parameters and their copy, the target
    network that Polyak averaging (`polyak`) then moves towards the online one."""
    params = critic.init(key, jnp.zeros((1, in_dim)), jnp.zeros((1, act_dim)))
    return params, jax.tree_util.tree_map(jnp.copy, params)


def gradient_step(loss_fn: Callable, params: Any, optimizer: optax.GradientTransformation,
                  opt_state: Any, *, has_aux: bool = False) -> tuple[Any, Any, Any]:
    """One optimiser step on loss_fn(params): (loss_fn's output, new params, new opt state)."""
    out, grads = jax.value_and_grad(loss_fn, has_aux=has_aux)(params)
    updates, opt_state = optimizer.update(grads, opt_state)
    return out, optax.apply_updates(params, updates), opt_state


def scanned_train_steps(one_step: Callable, steps_per_call: int, table: TransitionTable
                        ) -> Callable:
    """train_steps(state, key) of the method protocol: `steps_per_call` calls of
    one_step(state, key_i, table) -> (state, metrics) in one jitted lax.scan, key_i =
    fold_in(key, i), the metrics averaged over the call."""

    @jax.jit
    def scanned(state, key: jax.Array, table: TransitionTable):
        def body(s, i):
            return one_step(s, jax.random.fold_in(key, i), table)

        state, metrics = jax.lax.scan(body, state, jnp.arange(steps_per_call))
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def train_steps(state, key: jax.Array):
        # The table is an argument of the compiled program, not a constant baked into it.
        return scanned(state, key, table)

    return train_steps


def deterministic_policy(action: Callable[[jax.Array], jax.Array], data: MethodData,
                         goal_source: str) -> Policy:
    """The evaluation Policy of an actor: action(x [1, in_dim]) -> [1, act_dim], x the
    normalised observation with the goal of `goal_source` appended; no randomness, the policy
    state counts the steps."""

    def init_fn(observation, goal, key):
        del observation, goal, key
        return jnp.zeros((), jnp.int32)

    def act(pstate, observation, goal, key, previous_reward):
        del key, previous_reward
        x = policy_input(data.normalizers, goal_source, observation, goal)
        return action(x[None])[0], pstate + 1

    return Policy(init=init_fn, act=act)
