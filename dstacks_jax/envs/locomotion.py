"""Hopper, Walker2d, HalfCheetah with gymnasium MuJoCo v5 semantics, in MJX or MuJoCo C.

Models are gymnasium's own XML files (read from the installed gymnasium package). Stepped in
MJX from the same state with the same actions they track gymnasium's CPU envs closely (hopper
observations within ~1e-4, equal returns; tests/test_envs_locomotion.py checks parity); brax's
own envs use other physics (Euler integration, fewer solver iterations, only the feet collide)
and do not match D4RL's reference returns.

v5 semantics, for each env (`LocomotionSpec` holds the numbers):
  obs = [qpos[1:], qvel] (x position excluded; hopper / walker2d clip qvel to [-10, 10]);
  reward = forward_weight * dx/dt + healthy_reward * is_healthy - ctrl_weight * |a|^2;
  done = not is_healthy (hopper, walker2d), never (halfcheetah);
  reset: qpos0 + U(-s, s); qvel U(-s, s) (hopper, walker2d) or s * N(0, 1) (halfcheetah).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State

from dstacks_jax.envs.base import MujocoEnv

EPISODE_LENGTH = 1000


@dataclasses.dataclass(frozen=True)
class LocomotionSpec:
    """Constants of one gymnasium v5 locomotion env."""

    xml_file: str
    frame_skip: int
    ctrl_cost_weight: float
    reset_noise_scale: float
    healthy_reward: float = 0.0
    terminates: bool = False
    # (low, high) open intervals; None = no check.
    healthy_z: tuple[float, float] | None = None
    healthy_angle: tuple[float, float] | None = None
    # Applies to state_vector()[2:] = concat(qpos, qvel)[2:] (hopper only).
    healthy_state: tuple[float, float] | None = None
    qvel_obs_clip: float | None = None
    gaussian_qvel_noise: bool = False
    forward_reward_weight: float = 1.0


SPECS: dict[str, LocomotionSpec] = {
    "hopper": LocomotionSpec(
        xml_file="hopper.xml", frame_skip=4, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
        healthy_reward=1.0, terminates=True, healthy_z=(0.7, float("inf")),
        healthy_angle=(-0.2, 0.2), healthy_state=(-100.0, 100.0), qvel_obs_clip=10.0),
    "walker2d": LocomotionSpec(
        xml_file="walker2d_v5.xml", frame_skip=4, ctrl_cost_weight=1e-3, reset_noise_scale=5e-3,
        healthy_reward=1.0, terminates=True, healthy_z=(0.8, 2.0), healthy_angle=(-1.0, 1.0),
        qvel_obs_clip=10.0),
    "halfcheetah": LocomotionSpec(
        xml_file="half_cheetah.xml", frame_skip=5, ctrl_cost_weight=0.1, reset_noise_scale=0.1,
        gaussian_qvel_noise=True),
}


def gymnasium_xml_path(xml_file: str) -> str:
    """Path of one of gymnasium's MuJoCo XML files in the installed package."""
    # find_spec locates the package without importing gymnasium's env modules.
    spec = importlib.util.find_spec("gymnasium")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("gymnasium is not installed; its MuJoCo XML files are needed")
    root = spec.submodule_search_locations[0]
    path = os.path.join(root, "envs", "mujoco", "assets", xml_file)
    if not os.path.exists(path):
        raise FileNotFoundError(f"gymnasium asset {xml_file!r} not found at {path}")
    return path


def load_model(path: str) -> mujoco.MjModel:
    """Compiles an MJCF file like `MjModel.from_xml_path`, but applies a compiler
    `settotalmass` (half_cheetah.xml has one) after compiling, the way MuJoCo's
    deprecation notice asks; the result is identical and MuJoCo writes no
    MUJOCO_LOG.TXT warning into the working directory."""
    spec = mujoco.MjSpec.from_file(path)
    total = spec.compiler.settotalmass
    spec.compiler.settotalmass = -1.0
    model = spec.compile()
    if total > 0:
        mujoco.mj_setTotalmass(model, total)
        mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


def _inside(x: jax.Array, bounds: tuple[float, float] | None) -> jax.Array:
    if bounds is None:
        return jnp.ones((), bool)
    return jnp.all((x > bounds[0]) & (x < bounds[1]))


class Locomotion(MujocoEnv):
    """name: "hopper" | "walker2d" | "halfcheetah"."""

    goal_size = 0
    episode_length = EPISODE_LENGTH

    def __init__(self, name: str, *, physics: str = "mjx"):
        if name not in SPECS:
            raise ValueError(f"locomotion env must be one of {sorted(SPECS)}, got {name!r}")
        self.name = name
        self.spec = SPECS[name]
        mj_model = load_model(gymnasium_xml_path(self.spec.xml_file))
        self.obs_layout = (int(mj_model.nq) - 1, int(mj_model.nv))
        self._qpos0 = jnp.asarray(mj_model.qpos0, jnp.float32)
        super().__init__(mj_model, n_frames=self.spec.frame_skip, physics=physics)

    def reset(self, rng: jax.Array) -> State:
        k_pos, k_vel = jax.random.split(rng)
        s = self.spec.reset_noise_scale
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self._qpos0 + jax.random.uniform(k_pos, (nq,), minval=-s, maxval=s)
        if self.spec.gaussian_qvel_noise:
            qvel = s * jax.random.normal(k_vel, (nv,))
        else:
            qvel = jax.random.uniform(k_vel, (nv,), minval=-s, maxval=s)
        return self.reset_to(qpos, qvel)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, goal: jax.Array | None = None) -> State:
        ps = self.physics.init(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
        zero = jnp.zeros((), jnp.float32)
        metrics = {"reward_forward": zero, "reward_ctrl": zero, "reward_survive": zero,
                   "x_position": ps.qpos[0], "x_velocity": zero}
        return self._state(ps, self._obs(ps), jnp.zeros((0,), jnp.float32), metrics)

    def _obs(self, ps) -> jax.Array:
        qvel = ps.qvel
        if self.spec.qvel_obs_clip is not None:
            qvel = jnp.clip(qvel, -self.spec.qvel_obs_clip, self.spec.qvel_obs_clip)
        return jnp.concatenate([ps.qpos[1:], qvel])

    def is_healthy(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """Gymnasium v5's health check (strict inequalities). qpos: [nq], qvel: [nv]."""
        spec = self.spec
        state_vec = jnp.concatenate([qpos, qvel])[2:]
        return (_inside(qpos[1], spec.healthy_z) & _inside(qpos[2], spec.healthy_angle)
                & _inside(state_vec, spec.healthy_state))

    def step(self, state: State, action: jax.Array) -> State:
        """action: [act_dim]; MuJoCo clamps it to ctrlrange, the ctrl cost uses it raw."""
        spec = self.spec
        x_before = state.pipeline_state.qpos[0]
        ps = self.physics.step(state.pipeline_state, action)
        x_velocity = (ps.qpos[0] - x_before) / self.dt
        forward = spec.forward_reward_weight * x_velocity
        ctrl_cost = spec.ctrl_cost_weight * jnp.sum(jnp.square(action))
        healthy = self.is_healthy(ps.qpos, ps.qvel)
        survive = spec.healthy_reward * healthy.astype(jnp.float32)
        done = (~healthy).astype(jnp.float32) if spec.terminates else jnp.zeros((), jnp.float32)
        # Merged into the incoming metrics: brax wrappers (EvalWrapper) add keys before a step
        # and need them back for their scan carry.
        metrics = {"reward_forward": forward, "reward_ctrl": -ctrl_cost, "reward_survive": survive,
                   "x_position": ps.qpos[0], "x_velocity": x_velocity}
        return state.replace(pipeline_state=ps, obs=self._obs(ps),
                             reward=forward + survive - ctrl_cost, done=done,
                             metrics={**state.metrics, **metrics})
