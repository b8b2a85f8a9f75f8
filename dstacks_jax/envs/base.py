"""Shared base of our MuJoCo envs: brax's `Env` interface over a swappable `Physics`.

State is brax's `State`: `pipeline_state` is the physics state (`mjx.Data` or
`CState`, both with `.qpos` / `.qvel`), `obs: [obs_dim]`, `reward: []`, `done: []`
(float 0/1), `info["goal"]: [goal_size]`.
"""

from __future__ import annotations

import abc
import copy

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State

from dstacks_jax.envs.physics import PHYSICS_NAMES, Physics, make_physics


class MujocoEnv(Env, abc.ABC):
    """Base: subclasses set the model and implement reset / step.

    Attributes (static):
      name: registry name, e.g. "hopper", used for score normalisation.
      episode_length: the evaluation horizon (D4RL's max episode steps).
      goal_size: length of `state.info["goal"]`.
      obs_layout: (number of position dims, number of velocity dims) in `obs`,
        positions first, used by the POMDP occlusion presets.
    """

    name: str
    episode_length: int
    goal_size: int
    obs_layout: tuple[int, int]

    def __init__(self, mj_model: mujoco.MjModel, n_frames: int, physics: str,
                 qvel_clip: float | None = None):
        if physics not in PHYSICS_NAMES:
            raise ValueError(f"physics must be one of {PHYSICS_NAMES}, got {physics!r}")
        self.mj_model = mj_model
        self._n_frames = n_frames
        self._qvel_clip = qvel_clip
        self._physics_name = physics
        self.physics: Physics = make_physics(physics, mj_model, n_frames, qvel_clip)

    def with_physics(self, physics: str) -> "MujocoEnv":
        """The same env stepped by another engine ("mjx" or "cpu")."""
        if physics == self._physics_name:
            return self
        if physics not in PHYSICS_NAMES:
            raise ValueError(f"physics must be one of {PHYSICS_NAMES}, got {physics!r}")
        new = copy.copy(self)
        new._physics_name = physics
        new.physics = make_physics(physics, self.mj_model, self._n_frames, self._qvel_clip)
        return new

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.mj_model.opt.timestep) * self._n_frames

    @property
    def backend(self) -> str:
        return self._physics_name

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def observation_size(self) -> int:
        return int(sum(self.obs_layout))

    @abc.abstractmethod
    def reset_to(self, qpos: jax.Array, qvel: jax.Array, goal: jax.Array | None = None) -> State:
        """Start an episode from a given state. qpos: [nq], qvel: [nv], goal: [goal_size]."""

    def _state(self, ps, obs, goal, metrics) -> State:
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=ps, obs=obs, reward=zero, done=zero,
                     metrics=metrics, info={"goal": goal})
