"""Networks shared by the Q-learning baselines: Q ensembles, a value MLP and Gaussian actors.

All take the (normalised) observation, with any goal appended, as `x: [..., in_dim]`; actions
are in env units on the [-1, 1] box.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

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
