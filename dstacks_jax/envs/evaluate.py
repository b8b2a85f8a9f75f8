"""Batched evaluation: N episodes in ONE jitted `lax.scan` over time.

The policy is written unbatched and vmapped here; every step calls it once on the
whole batch. Episodes that end (`state.done`) keep stepping inside the batch but stop
accumulating reward and length (done-masks), so all shapes stay static.

Physics backend ("auto" picks by platform, `choose_backend`):
  * "mjx": MJX physics inside the scan (the GPU path);
  * "cpu": MuJoCo C physics through `jax.pure_callback` inside the same scan, the
    policy still jitted. Measured on the 2-core CPU (benchmarks/bench_envs.py,
    results/bench/bench_envs_cpu.json, random policy, 50-step scans, env steps/s):
      hopper  N=1/16/64/256: mjx 302 / 1,265 / 529 / 463;  cpu 4,934 / 9,987 / 14,598 / 14,745
      maze2d  N=1/16/64/256: mjx 9,888 / 47,796 / 64,596 / 16,299;  cpu 6,452 / 43,778 / 76,501 / 96,469
    and the first call compiles in ~1 s (cpu) vs 6-60 s (mjx). So "auto" takes "cpu"
    on a CPU platform and "mjx" on GPU / TPU.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.envs.physics import PHYSICS_NAMES
from dstacks_jax.envs.scores import canonical_env_name, normalized_score

BACKENDS = ("auto",) + PHYSICS_NAMES
PolicyState = Any


class Policy(NamedTuple):
    """Unbatched pure functions; `evaluate` vmaps them over episodes.

    init(obs: [obs_dim], goal: [goal_size], key) -> PolicyState (any pytree)
    act(state, obs: [obs_dim], goal: [goal_size], key, previous_reward: []) -> (action: [act_dim],
        PolicyState), where previous_reward is the reward of the previous step (0 at the first):
        a Decision Stack conditions its reward and action modules on the real past rewards.
    """

    init: Callable[[jax.Array, jax.Array, jax.Array], PolicyState]
    act: Callable[[PolicyState, jax.Array, jax.Array, jax.Array, jax.Array],
                  tuple[jax.Array, PolicyState]]


class Trajectories(NamedTuple):
    """observations: [N, T, obs_dim] (o_t, the policy's input at step t);
    actions: [N, T, act_dim]; rewards: [N, T] (0 after the episode ended);
    dones: [N, T] bool (episode over after step t); goals: [N, goal_size]."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    dones: jax.Array
    goals: jax.Array


class EvalResult(NamedTuple):
    """returns, lengths, scores: [N] (scores on D4RL's 0-100 scale, NaN for envs
    without reference returns); score_mean and score_stderr (std / sqrt(N), ddof 1)."""

    returns: np.ndarray
    lengths: np.ndarray
    scores: np.ndarray
    score_mean: float
    score_stderr: float
    backend: str
    trajectories: Trajectories | None = None


def choose_backend(backend: str = "auto") -> str:
    """"auto" -> "cpu" (MuJoCo C) when JAX's default platform is CPU, else "mjx"."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    return "cpu" if jax.default_backend() == "cpu" else "mjx"


def _with_backend(env, backend: str):
    if hasattr(env, "with_physics"):
        return env.with_physics(backend)
    if backend == "cpu":
        raise ValueError("backend='cpu' needs an env with with_physics(); got "
                         f"{type(env).__name__}; use backend='mjx'")
    return env


def _rollout_fn(policy: Policy, env, num_episodes: int, max_steps: int, keep_traj: bool):
    """Returns rollout(key) -> (returns [N], lengths [N], Trajectories | None)."""
    n = num_episodes
    act = jax.vmap(policy.act)
    env_step = jax.vmap(env.step)

    def rollout(key: jax.Array):
        k_reset, k_init, k_act = jax.random.split(key, 3)
        states = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        goals = states.info["goal"]
        pstate = jax.vmap(policy.init)(states.obs, goals, jax.random.split(k_init, n))

        def body(carry, t):
            states, pstate, done, ret, length, previous_reward = carry
            keys = jax.random.split(jax.random.fold_in(k_act, t), n)
            actions, pstate = act(pstate, states.obs, goals, keys, previous_reward)
            nxt = env_step(states, actions)
            alive = ~done
            # where, not multiply: a diverged finished episode may hold NaNs.
            reward = jnp.where(alive, nxt.reward, 0.0)
            done_new = done | (nxt.done > 0)
            out = (states.obs, actions, reward, done_new) if keep_traj else None
            carry = (nxt, pstate, done_new, ret + reward, length + alive.astype(jnp.int32),
                     nxt.reward)
            return carry, out

        init = (states, pstate, jnp.zeros((n,), bool), jnp.zeros((n,), jnp.float32),
                jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.float32))
        (_, _, _, returns, lengths, _), out = jax.lax.scan(body, init, jnp.arange(max_steps))
        traj = None
        if keep_traj:
            obs, actions, rewards, dones = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)
            traj = Trajectories(obs, actions, rewards, dones, goals)
        return returns, lengths, traj

    return rollout


def _scores(env_name: str, returns: np.ndarray) -> np.ndarray:
    try:
        canonical_env_name(env_name)
    except ValueError:
        return np.full_like(returns, np.nan)
    return normalized_score(env_name, returns)


def make_evaluate(policy: Policy, env, num_episodes: int, *, max_steps: int | None = None,
                  backend: str = "auto", return_trajectories: bool = False
                  ) -> Callable[[jax.Array], EvalResult]:
    """Builds (and jits once) evaluate_fn(key) -> EvalResult; reuse it to avoid recompiles."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    max_steps = env.episode_length if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    physics = choose_backend(backend)
    env = _with_backend(env, physics)
    rollout = jax.jit(_rollout_fn(policy, env, num_episodes, max_steps, return_trajectories))
    name = getattr(env, "name", "")

    def evaluate_fn(key: jax.Array) -> EvalResult:
        returns, lengths, traj = rollout(key)
        returns_np = np.asarray(returns, np.float64)
        scores = _scores(name, returns_np)
        stderr = float(np.std(scores, ddof=1) / np.sqrt(len(scores))) if len(scores) > 1 else 0.0
        return EvalResult(returns_np, np.asarray(lengths), scores, float(np.mean(scores)),
                          stderr, physics, traj)

    return evaluate_fn


def evaluate(policy: Policy, env, num_episodes: int, key: jax.Array, *,
             max_steps: int | None = None, backend: str = "auto",
             return_trajectories: bool = False) -> EvalResult:
    """Runs `num_episodes` episodes of `policy` in `env` in one jitted scan.

    backend: "auto" | "mjx" | "cpu" (see module docstring). max_steps defaults to
    env.episode_length. Returns per-episode returns / lengths / normalised scores, their
    mean and standard error, and optionally the trajectories.
    """
    fn = make_evaluate(policy, env, num_episodes, max_steps=max_steps, backend=backend,
                       return_trajectories=return_trajectories)
    return fn(key)


__all__ = ["BACKENDS", "EvalResult", "Policy", "Trajectories", "choose_backend", "evaluate",
           "make_evaluate"]
