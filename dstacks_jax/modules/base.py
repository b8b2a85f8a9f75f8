"""What the three modules share: the module interface, the training window and the planning context.

A module is a triple of pure functions built once from its config (`Module`):
    init(key) -> params
    loss(params, window, key) -> (scalar loss, metrics)
    sample(params, context, key) -> prediction
Everything is batched over a leading axis B; the stack calls `sample` with B = 1 and users `vmap`
the stack over environments.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

Params = Any


@struct.dataclass
class Window:
    """A batch of training windows in model units (normalised observations/actions, scaled rewards).

    observations: [B, L, obs_dim]; actions: [B, L, act_dim]; rewards: [B, L];
    valid: [B, L] (False on padding past the episode end); goal: [B, goal_dim].
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    valid: jax.Array
    goal: jax.Array

    def truncate(self, length: int) -> "Window":
        """The first `length` steps of every window (each module trains on its own length)."""
        return Window(
            observations=self.observations[:, :length],
            actions=self.actions[:, :length],
            rewards=self.rewards[:, :length],
            valid=self.valid[:, :length],
            goal=self.goal)


@struct.dataclass
class Context:
    """What a module conditions on when it plans, in model units.

    observations: [B, L, obs_dim]; rewards: [B, L]; actions: [B, L, act_dim]; goal: [B, goal_dim].
    position: int32 scalar, the index of the current step: observations at indices <= position are
    real, rewards and actions at indices < position are real; later entries are placeholders or
    the plans of earlier modules (under ordering "rsa" the observation module's `rewards` are the
    reward module's plan, mapped to the plan positions).
    obs_inpaint_mask / obs_inpaint_values: [B, L, obs_dim], extra fixed observation entries for a
    diffusion observation module (e.g. the goal at the final positions), on top of the history.
    previous_plan: [B, L, obs_dim] plan of the last call, for warm-started diffusion; shift: how
    many steps the window moved since then.
    guidance_weight / temperature: [] sampling controls of a diffusion module (traced; None = the
    module config's values); other kinds ignore them.
    """

    observations: jax.Array
    rewards: jax.Array
    actions: jax.Array
    goal: jax.Array
    position: jax.Array
    obs_inpaint_mask: jax.Array | None = None
    obs_inpaint_values: jax.Array | None = None
    previous_plan: jax.Array | None = None
    shift: jax.Array | None = None
    guidance_weight: jax.Array | None = None
    temperature: jax.Array | None = None


class Module(NamedTuple):
    """A module: pure functions plus the static facts the stack needs."""

    name: str  # observation | reward | action
    kind: str  # diffusion | transformer | mlp
    init: Callable[[jax.Array], Params]
    loss: Callable[[Params, Window, jax.Array], tuple[jax.Array, dict]]
    sample: Callable[[Params, Context, jax.Array], jax.Array]
    length: int  # window length the module trains and plans on


def weighted_mse(prediction: jax.Array, target: jax.Array, weights: jax.Array) -> jax.Array:
    """sum(w (prediction - target)^2) / sum(w): weights broadcast over trailing feature dims."""
    chex.assert_equal_shape([prediction, target])
    weights = jnp.broadcast_to(weights.reshape(weights.shape + (1,) * (prediction.ndim - weights.ndim)),
                               prediction.shape).astype(jnp.float32)
    error = jnp.square(prediction.astype(jnp.float32) - target.astype(jnp.float32))
    return jnp.sum(weights * error) / jnp.maximum(jnp.sum(weights), 1.0)


def positions_before(length: int, position: jax.Array) -> jax.Array:
    """[length] bool mask of indices < position (position may be traced)."""
    return jnp.arange(length) < position


def shift_right(sequence: jax.Array) -> jax.Array:
    """[B, L, D] -> [B, L, D] with a zero start token: decoder inputs for teacher forcing."""
    start = jnp.zeros_like(sequence[:, :1])
    return jnp.concatenate([start, sequence[:, :-1]], axis=1)


def dtype_from_name(name: str) -> Any:
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[name]


def pad_length(length: int, multiple: int) -> int:
    """Smallest multiple of `multiple` that is >= length (U-Nets need divisible lengths)."""
    return -(-length // multiple) * multiple
