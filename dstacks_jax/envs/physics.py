"""Two interchangeable physics engines behind one pure interface.

An env holds a `Physics` and never touches MuJoCo directly:

    ps = physics.init(qpos, qvel)      # ps.qpos: [nq], ps.qvel: [nv]
    ps = physics.step(ps, ctrl)        # n_frames physics steps with ctrl: [nu]

* `MjxPhysics` steps the model with mujoco-mjx (jit / vmap / GPU friendly).
* `CPhysics` steps MuJoCo's C engine on the host through `jax.pure_callback`, so a
  jitted policy and one `lax.scan` still drive it. Under `vmap` the callback receives
  the whole batch at once (`vmap_method="broadcast_all"`) and loops over it in C.
  Its full float64 integration state travels through JAX as raw uint32 words, so no
  precision is lost between steps (JAX runs in float32 by default).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from typing import Protocol

import jax
import jax.numpy as jnp
import flax.struct
import mujoco
import numpy as np
from mujoco import mjx

PHYSICS_NAMES = ("mjx", "cpu")

# mjSTATE_INTEGRATION: everything mj_step reads (time, qpos, qvel, act, warm start,
# ctrl, applied forces, mocap, ...), so set/get round trips are exact.
_C_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


class Physics(Protocol):
    """What an env needs from a physics engine."""

    mj_model: mujoco.MjModel
    n_frames: int

    def init(self, qpos: jax.Array, qvel: jax.Array): ...

    def step(self, ps, ctrl: jax.Array): ...


@contextlib.contextmanager
def _mjx_numerics():
    """Numerics while tracing MJX. Its own code relies on implicit rank promotion
    (callers may run with jax_numpy_rank_promotion="raise", as our tests do), and its
    small float32 matmuls must not drop to TF32 on GPUs (XLA's default precision
    there), which would break parity with MuJoCo C; the matrices are tiny, so
    "highest" costs little."""
    with jax.numpy_rank_promotion("allow"), jax.default_matmul_precision("highest"):
        yield


def _clip_qvel(qvel, qvel_clip: float | None):
    return qvel if qvel_clip is None else jnp.clip(qvel, -qvel_clip, qvel_clip)


@dataclasses.dataclass(frozen=True, eq=False)
class MjxPhysics:
    """mujoco-mjx engine. `qvel_clip` clips velocities before each env step (Maze2D)."""

    mj_model: mujoco.MjModel
    model: mjx.Model
    n_frames: int
    qvel_clip: float | None = None

    @classmethod
    def create(cls, mj_model: mujoco.MjModel, n_frames: int, qvel_clip: float | None = None):
        return cls(mj_model, mjx.put_model(mj_model), n_frames, qvel_clip)

    def init(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """qpos: [nq], qvel: [nv] -> mjx.Data after mj_forward.

        The data is built inside the (possibly vmapped) call: on XLA:CPU that is about 100x
        faster than broadcasting one closed-over Data through vmap.
        """
        with _mjx_numerics():
            data = mjx.make_data(self.model)
            data = data.replace(qpos=qpos, qvel=qvel)
            return mjx.forward(self.model, data)

    def step(self, ps: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        ps = ps.replace(qvel=_clip_qvel(ps.qvel, self.qvel_clip), ctrl=ctrl)

        def one(data, _):
            return mjx.step(self.model, data), None

        with _mjx_numerics():
            return jax.lax.scan(one, ps, (), self.n_frames)[0]


@flax.struct.dataclass
class CState:
    """Physics state of the C engine as JAX arrays.

    qpos: [nq] float32, qvel: [nv] float32 (read-only views for observations);
    raw: [2 * state_size] uint32, the exact float64 integration state.
    """

    qpos: jax.Array
    qvel: jax.Array
    raw: jax.Array


def _as_batch(x: np.ndarray, width: int) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x).reshape(-1, width))


@dataclasses.dataclass(frozen=True, eq=False)
class CPhysics:
    """MuJoCo C engine stepped on the host via `jax.pure_callback`."""

    mj_model: mujoco.MjModel
    n_frames: int
    qvel_clip: float | None = None

    @classmethod
    def create(cls, mj_model: mujoco.MjModel, n_frames: int, qvel_clip: float | None = None):
        return cls(mj_model, n_frames, qvel_clip)

    def __post_init__(self):
        # One scratch MjData reused by every callback (under a lock, in case XLA runs
        # callbacks from several threads): building one per call cost more than
        # stepping a small model. Not thread-local: XLA's callback threads get a fresh
        # Python thread state per call, and freeing an MjData at its teardown crashed.
        object.__setattr__(self, "_scratch", mujoco.MjData(self.mj_model))
        object.__setattr__(self, "_lock", threading.Lock())

    @property
    def _state_size(self) -> int:
        return mujoco.mj_stateSize(self.mj_model, _C_STATE_SPEC)

    def _shapes(self, lead: tuple[int, ...]):
        m = self.mj_model
        return (
            jax.ShapeDtypeStruct(lead + (m.nq,), jnp.float32),
            jax.ShapeDtypeStruct(lead + (m.nv,), jnp.float32),
            jax.ShapeDtypeStruct(lead + (2 * self._state_size,), jnp.uint32),
        )

    def _pack(self, data: mujoco.MjData, out: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, i: int):
        mujoco.mj_getState(self.mj_model, data, out[i], _C_STATE_SPEC)
        qpos[i] = data.qpos
        qvel[i] = data.qvel

    def _host_init(self, qpos: np.ndarray, qvel: np.ndarray):
        m = self.mj_model
        lead = np.shape(qpos)[:-1]
        qpos_in, qvel_in = _as_batch(qpos, m.nq), _as_batch(qvel, m.nv)
        n = qpos_in.shape[0]
        out = np.empty((n, self._state_size), np.float64)
        qp, qv = np.empty((n, m.nq), np.float32), np.empty((n, m.nv), np.float32)
        with self._lock:
            data = self._scratch
            for i in range(n):
                mujoco.mj_resetData(m, data)
                data.qpos[:] = qpos_in[i]
                data.qvel[:] = qvel_in[i]
                mujoco.mj_forward(m, data)
                self._pack(data, out, qp, qv, i)
        return self._unbatch(lead, qp, qv, out)

    def _host_step(self, raw: np.ndarray, ctrl: np.ndarray):
        m = self.mj_model
        lead = np.shape(raw)[:-1]
        state = _as_batch(raw, 2 * self._state_size).view(np.float64)
        ctrl_in = _as_batch(ctrl, m.nu).astype(np.float64)
        n = state.shape[0]
        out = np.empty_like(state)
        qp, qv = np.empty((n, m.nq), np.float32), np.empty((n, m.nv), np.float32)
        with self._lock:
            data = self._scratch
            for i in range(n):
                mujoco.mj_setState(m, data, state[i], _C_STATE_SPEC)
                if self.qvel_clip is not None:
                    data.qvel[:] = np.clip(data.qvel, -self.qvel_clip, self.qvel_clip)
                data.ctrl[:] = ctrl_in[i]
                mujoco.mj_step(m, data, nstep=self.n_frames)
                self._pack(data, out, qp, qv, i)
        return self._unbatch(lead, qp, qv, out)

    def _unbatch(self, lead, qp, qv, out):
        m = self.mj_model
        return (
            qp.reshape(lead + (m.nq,)),
            qv.reshape(lead + (m.nv,)),
            out.view(np.uint32).reshape(lead + (2 * self._state_size,)),
        )

    def init(self, qpos: jax.Array, qvel: jax.Array) -> CState:
        """qpos: [nq], qvel: [nv] -> CState after mj_forward."""
        qp, qv, raw = jax.pure_callback(
            self._host_init, self._shapes(()), qpos, qvel, vmap_method="broadcast_all"
        )
        return CState(qp, qv, raw)

    def step(self, ps: CState, ctrl: jax.Array) -> CState:
        """ctrl: [nu]; clamping to ctrlrange is MuJoCo's, as in gymnasium."""
        qp, qv, raw = jax.pure_callback(
            self._host_step, self._shapes(()), ps.raw, ctrl.astype(jnp.float32),
            vmap_method="broadcast_all",
        )
        return CState(qp, qv, raw)


def make_physics(name: str, mj_model: mujoco.MjModel, n_frames: int, qvel_clip: float | None = None):
    """Registry lookup: name in PHYSICS_NAMES."""
    builders = {"mjx": MjxPhysics.create, "cpu": CPhysics.create}
    if name not in builders:
        raise ValueError(f"physics must be one of {PHYSICS_NAMES}, got {name!r}")
    return builders[name](mj_model, n_frames, qvel_clip)
