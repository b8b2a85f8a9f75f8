"""Env variants of the paper: POMDP occlusion and transformed actions.

Both are brax `Wrapper`s (attributes such as `episode_length`, `goal_size`, `name` pass
through to the inner env) and survive `with_physics`. Reward variants (sparse / dense)
are an option of `Maze2D` itself, because the reward needs the unoccluded position.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State, Wrapper

# The paper's occlusion variants (docs/hyperparameters.md): the main POMDP tables drop the last
# two velocity dims; its appendix also drops the first / middle two velocity dims or
# the first two position dims.
POMDP_PRESETS = ("last2_velocity", "first2_velocity", "middle2_velocity", "first2_position")
ACTION_TRANSFORMS = ("reflect_x", "rotate30")


class EnvWrapper(Wrapper):
    """A brax Wrapper that can rebuild itself around an env with other physics."""

    def _rewrap(self, env) -> "EnvWrapper":
        raise NotImplementedError

    def with_physics(self, physics: str) -> "EnvWrapper":
        return self._rewrap(self.env.with_physics(physics))


def occluded_indices(preset: str, obs_layout: tuple[int, int]) -> tuple[int, ...]:
    """Observation indices a preset hides. obs_layout: (position dims, velocity dims).

    Velocity dims start at index `obs_layout[0]`; "middle2_velocity" starts at
    pos_dim + (vel_dim - 2) // 2 (hopper: 7, 8; walker2d / halfcheetah: 11, 12).
    """
    pos_dim, vel_dim = obs_layout
    starts = {
        "last2_velocity": pos_dim + vel_dim - 2,
        "first2_velocity": pos_dim,
        "middle2_velocity": pos_dim + (vel_dim - 2) // 2,
        "first2_position": 0,
    }
    if preset not in starts:
        raise ValueError(f"pomdp must be one of {POMDP_PRESETS} or a sequence of indices, "
                         f"got {preset!r}")
    if (vel_dim if preset.endswith("velocity") else pos_dim) < 2:
        raise ValueError(f"pomdp={preset!r} needs >= 2 dims of that kind, layout {obs_layout}")
    return (starts[preset], starts[preset] + 1)


class ObservationOcclusion(EnvWrapper):
    """Drops observation dims. `state.info["full_obs"]` keeps the unoccluded vector.

    hidden: the indices to drop, or a preset name from POMDP_PRESETS.
    """

    def __init__(self, env, hidden: str | Sequence[int]):
        super().__init__(env)
        full_dim = int(sum(env.obs_layout))
        idx = occluded_indices(hidden, env.obs_layout) if isinstance(hidden, str) else tuple(
            int(i) for i in hidden)
        if not idx or len(set(idx)) != len(idx) or not all(0 <= i < full_dim for i in idx):
            raise ValueError(f"pomdp indices must be distinct and in [0, {full_dim}), got {idx}")
        self.hidden = hidden
        self.occluded = tuple(sorted(idx))
        self.kept = tuple(i for i in range(full_dim) if i not in self.occluded)
        self._kept = np.asarray(self.kept)

    def _rewrap(self, env):
        return ObservationOcclusion(env, self.hidden)

    @property
    def observation_size(self) -> int:
        return len(self.kept)

    def occlude(self, obs: jax.Array) -> jax.Array:
        """obs: [..., full_obs_dim] -> [..., len(kept)]."""
        return jnp.take(obs, self._kept, axis=-1)

    def _wrap(self, state: State) -> State:
        info = {**state.info, "full_obs": state.obs}
        return state.replace(obs=self.occlude(state.obs), info=info)

    def reset(self, rng: jax.Array) -> State:
        return self._wrap(self.env.reset(rng))

    def reset_to(self, qpos, qvel, goal=None) -> State:
        return self._wrap(self.env.reset_to(qpos, qvel, goal))

    def step(self, state: State, action: jax.Array) -> State:
        inner = state.replace(obs=state.info["full_obs"])
        return self._wrap(self.env.step(inner, action))


def action_matrix(name: str) -> np.ndarray:
    """[2, 2] matrix M applied as force = M @ action.

    reflect_x: reflection across the x-axis, (ax, ay) -> (ax, -ay).
    rotate30: counter-clockwise rotation by 30 degrees.
    """
    if name == "reflect_x":
        return np.array([[1.0, 0.0], [0.0, -1.0]], np.float32)
    if name == "rotate30":
        c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
        return np.array([[c, -s], [s, c]], np.float32)
    raise ValueError(f"action_transform must be one of {ACTION_TRANSFORMS}, got {name!r}")


class ActionTransform(EnvWrapper):
    """Applies a fixed linear map to 2-D actions before the inner env (which clips them)."""

    def __init__(self, env, transform: str):
        if env.action_size != 2:
            raise ValueError(f"action_transform={transform!r} needs a 2-D action, "
                             f"env {env.name!r} has action_size {env.action_size}")
        super().__init__(env)
        self.transform = transform
        self.matrix = jnp.asarray(action_matrix(transform))

    def _rewrap(self, env):
        return ActionTransform(env, self.transform)

    def transform_action(self, action: jax.Array) -> jax.Array:
        """action: [2] -> [2]."""
        return self.matrix @ action

    def reset(self, rng: jax.Array) -> State:
        return self.env.reset(rng)

    def reset_to(self, qpos, qvel, goal=None) -> State:
        return self.env.reset_to(qpos, qvel, goal)

    def step(self, state: State, action: jax.Array) -> State:
        return self.env.step(state, self.transform_action(action))
