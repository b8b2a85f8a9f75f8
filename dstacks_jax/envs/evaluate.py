"""Batched evaluation: N episodes in ONE jitted loop over time.

The policy is written unbatched and vmapped here; every step calls it once on the
whole batch. Episodes that end (`state.done`) keep stepping inside the batch but stop
accumulating reward and length (done-masks), so all shapes stay static; the loop stops early
once every episode of the batch has ended.

Policies. A `Policy` holds its weights as constants of the compiled rollout (each new value
compiles again). A `ParamPolicy` takes them as an argument: `make_evaluate` then returns
evaluate_fn(key, args), compiled once per shapes of `args`, and `make_sweep_evaluate` runs a
batch of S args (e.g. target returns or guidance weights) as S x N episodes of one program.

Physics backend ("auto" picks by platform, `choose_backend`):
  * "mjx": MJX physics inside the loop (the GPU path);
  * "cpu": MuJoCo C physics through `jax.pure_callback` inside the same loop, the
    policy still jitted. Measured on the 2-core CPU (benchmarks/bench_envs.py,
    results/bench/bench_envs_cpu.json, random policy, 50-step scans, env steps/s):
      hopper  N=1/16/64/256: mjx 302 / 1,265 / 529 / 463;  cpu 4,934 / 9,987 / 14,598 / 14,745
      maze2d  N=1/16/64/256: mjx 9,888 / 47,796 / 64,596 / 16,299;  cpu 6,452 / 43,778 / 76,501 / 96,469
    and the first call compiles in ~1 s (cpu) vs 6-60 s (mjx). So "auto" takes "cpu"
    on a CPU platform. On GPU / TPU it takes "mjx", except for small batches, where MuJoCo C
    measured faster on the H200 machine too (`HOST_PHYSICS_MAX_SEEDS`: hopper up to 256
    seeds, e.g. the paper's 15 episodes; maze2d up to 16).

Several devices (`devices=`). `devices=None` (the default) is the single-device
path above. `devices="all"` (every device of `jax.devices()`) or a sequence of devices shards the
episodes along their axis over a 1-D mesh (axis "episodes"): the per-episode reset, policy-init
and per-step keys are drawn exactly as the single-device run draws them, placed with a
`NamedSharding`, and one `shard_map` runs the same loop on each device's slice, so the results
equal the single-device run's within float tolerance. Returns / lengths come back as host arrays
of shape [N]; trajectories are global [N, ...] jax.Arrays (sharded over the mesh when N is a
multiple of the device count). Rules:
  * N not a multiple of the device count: the batch is padded to the next multiple with copies
    of the first episodes' keys; the extra episodes run and are dropped from the result (so
    e.g. 15 episodes spread over 8 GPUs as 16).
  * backend "cpu" with more than one device is a ValueError: its physics runs on the host
    through one callback whatever the mesh, so sharding would only add transfers. "auto" with
    more than one device picks "mjx" (also on a CPU platform: that is what the devices are for).
  * One device (a one-element sequence, or "all" on a one-device machine) is the single-device
    path, run on that device.
"""

from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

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


class ParamPolicy(NamedTuple):
    """A policy whose parameters are arguments of the compiled rollout, not constants.

    init(args, obs, goal, key) -> PolicyState; act(args, state, obs, goal, key, previous_reward)
    -> (action, PolicyState); `args` is any pytree (e.g. a Decision Stack's `PlannerInputs`),
    shared by every episode. `make_evaluate(policy, ...)` then returns evaluate_fn(key, args),
    which compiles once per shapes of `args`: new weights or settings of the same shapes reuse
    the program. `make_sweep_evaluate` runs a batch of `args` in one program.
    """

    init: Callable[[Any, jax.Array, jax.Array, jax.Array], PolicyState]
    act: Callable[[Any, PolicyState, jax.Array, jax.Array, jax.Array, jax.Array],
                  tuple[jax.Array, PolicyState]]


def as_param_policy(policy: Policy | ParamPolicy) -> ParamPolicy:
    """A ParamPolicy of either kind (a Policy ignores its args)."""
    if isinstance(policy, ParamPolicy):
        return policy
    return ParamPolicy(init=lambda args, *rest: policy.init(*rest),
                       act=lambda args, *rest: policy.act(*rest))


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


# On an accelerator the MuJoCo C path (physics on the host through a callback, policy on the
# device) still beats MJX at small batches: MJX's step looks latency-bound there. Largest number
# of seeds at which MuJoCo C measured faster on the H200 machine (16 host cores; results/bench/
# bench_envs_gpu_sweep_*_h200.*): hopper 6,773 vs 4,864 env steps/s at 256 seeds (MJX 2x faster
# at 1,024); maze2d-umaze 19,186 vs 14,476 at 16 (MJX 3x faster at 256). walker2d and halfcheetah
# are not measured: they take hopper's value (contact-rich locomotion, the same solver).
HOST_PHYSICS_MAX_SEEDS = {"maze2d": 16, "locomotion": 256}


def choose_backend(backend: str = "auto", env_name: str | None = None,
                   num_envs: int | None = None, platform: str | None = None) -> str:
    """"auto" -> "cpu" (MuJoCo C) when the platform (default: JAX's default backend) is CPU;
    on an accelerator "cpu" too for a batch of at most HOST_PHYSICS_MAX_SEEDS seeds of
    `env_name`'s family (when both are given), else "mjx"."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    platform = jax.default_backend() if platform is None else platform
    if platform == "cpu":
        return "cpu"
    if env_name is None or num_envs is None:
        return "mjx"
    family = "maze2d" if env_name.startswith("maze2d") else "locomotion"
    return "cpu" if num_envs <= HOST_PHYSICS_MAX_SEEDS[family] else "mjx"


def _auto_backend(backend: str, env, num_envs: int) -> str:
    """choose_backend for `env`: the size rule only where the env can switch to MuJoCo C."""
    name = getattr(env, "name", None) if hasattr(env, "with_physics") else None
    return choose_backend(backend, name, num_envs)


def _with_backend(env, backend: str):
    if hasattr(env, "with_physics"):
        return env.with_physics(backend)
    if backend == "cpu":
        raise ValueError("backend='cpu' needs an env with with_physics(); got "
                         f"{type(env).__name__}; use backend='mjx'")
    return env


def _run_episodes(policy: ParamPolicy, env, reset_keys: jax.Array, init_keys: jax.Array,
                   keys_at: Callable, xs: Any, keep_traj: bool,
                   report: Callable[[jax.Array], None], args: Any = (),
                   args_axes: Any = None, stop_when_done: bool = True):
    """The rollout of M = len(reset_keys) episodes as one loop over `xs` (one entry per step,
    a leading axis of length T in every leaf); keys_at(x) -> (t, [M] policy keys of step t).
    `args` go to the policy, vmapped over episodes with `args_axes` (None: shared by all).
    Returns (returns [M], lengths [M], Trajectories | None).

    The loop stops once every episode has ended (a `lax.while_loop` rather than a scan; unless
    `stop_when_done` is False, for timings of a fixed number of steps): the
    steps left would add nothing to any return or length, and a policy that falls early would
    otherwise pay for all T planning steps. The returns and lengths equal a full-length run's
    exactly; in the trajectories, the steps after the stop hold the last observations, zero
    actions and rewards and done = True (a full-length run holds physics stepped on past the
    end there: neither means anything after an episode's end)."""
    m = reset_keys.shape[0]
    num_steps = jax.tree.leaves(xs)[0].shape[0]
    act = jax.vmap(policy.act, in_axes=(args_axes, 0, 0, 0, 0, 0))
    env_step = jax.vmap(env.step)
    states = jax.vmap(env.reset)(reset_keys)
    goals = states.info["goal"]
    pstate = jax.vmap(policy.init, in_axes=(args_axes, 0, 0, 0))(args, states.obs, goals,
                                                                  init_keys)

    def step(carry, x):
        states, pstate, done, ret, length, previous_reward = carry
        t, keys = keys_at(x)
        actions, pstate = act(args, pstate, states.obs, goals, keys, previous_reward)
        nxt = env_step(states, actions)
        alive = ~done
        # where, not multiply: a diverged finished episode may hold NaNs.
        reward = jnp.where(alive, nxt.reward, 0.0)
        done_new = done | (nxt.done > 0)
        out = (states.obs, actions, reward, done_new)
        carry = (nxt, pstate, done_new, ret + reward, length + alive.astype(jnp.int32),
                 nxt.reward)
        report(t)
        return carry, out

    init = (states, pstate, jnp.zeros((m,), bool), jnp.zeros((m,), jnp.float32),
            jnp.zeros((m,), jnp.int32), jnp.zeros((m,), jnp.float32))
    buffers = None
    if keep_traj:
        # The trajectory buffers, [T, M, ...], shaped by one abstract step (traced only then);
        # dones start True, so the steps after an early stop read as ended.
        shapes = jax.eval_shape(step, init, jax.tree.map(lambda a: a[0], xs))[1]
        buffers = tuple(jnp.full((num_steps,) + s.shape, fill, s.dtype)
                        for s, fill in zip(shapes, (0, 0, 0, True)))

    def running(loop):
        i, carry, _ = loop
        return (i < num_steps) & ~(stop_when_done & jnp.all(carry[2]))

    def body(loop):
        i, carry, buffers = loop
        carry, out = step(carry, jax.tree.map(lambda a: a[i], xs))
        if keep_traj:
            buffers = jax.tree.map(lambda b, v: b.at[i].set(v), buffers, out)
        return i + 1, carry, buffers

    i, final, buffers = jax.lax.while_loop(running, body, (jnp.asarray(0), init, buffers))
    # An early stop still reports the last step, so a progress bar closes at its total.
    jax.lax.cond(i < num_steps, lambda: report(jnp.asarray(num_steps - 1)), lambda: None)
    states, _, _, returns, lengths, _ = final
    traj = None
    if keep_traj:
        # The steps after an early stop: the last observation held (the buffers' zeros there).
        obs = jnp.where((jnp.arange(num_steps) >= i).reshape((-1,) + (1,) * states.obs.ndim),
                        states.obs[None], buffers[0])
        obs, actions, rewards, dones = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1),
                                                    (obs,) + buffers[1:])
        traj = Trajectories(obs, actions, rewards, dones, goals)
    return returns, lengths, traj


def _rollout_fn(policy: Policy | ParamPolicy, env, num_episodes: int, max_steps: int,
                keep_traj: bool, progress: Callable[[int, int], None] | None = None,
                stop_when_done: bool = True):
    """Returns rollout(key, args=()) -> (returns [N], lengths [N], Trajectories | None)."""
    n = num_episodes
    report = _progress_reporter(progress, max_steps)
    policy = as_param_policy(policy)

    def rollout(key: jax.Array, args: Any = ()):
        k_reset, k_init, k_act = jax.random.split(key, 3)
        keys_at = lambda t: (t, jax.random.split(jax.random.fold_in(k_act, t), n))
        return _run_episodes(policy, env, jax.random.split(k_reset, n),
                             jax.random.split(k_init, n), keys_at, jnp.arange(max_steps),
                             keep_traj, report, args, stop_when_done=stop_when_done)

    return rollout


def _sweep_size(args: Any, axes: Any) -> int:
    """S, the common leading size of the leaves of `args` that `axes` (a prefix of `args`, 0 or
    None per subtree) marks as swept; ValueError when none is swept or the sizes differ."""
    sizes = []

    def visit(axis, subtree):
        if axis is None:
            return
        if axis != 0:
            raise ValueError(f"sweep axes must be 0 or None, got {axis!r}")
        sizes.extend(int(jnp.shape(leaf)[0]) if jnp.ndim(leaf) else -1
                     for leaf in jax.tree.leaves(subtree))

    jax.tree.map(visit, axes, args, is_leaf=lambda x: x is None)
    if not sizes:
        raise ValueError("the sweep axes mark no leaf of args as swept (axis 0)")
    if min(sizes) < 1 or len(set(sizes)) != 1:
        raise ValueError(f"every swept leaf needs the same leading sweep size >= 1, got "
                         f"{sorted(set(sizes))} (-1: a scalar)")
    return sizes[0]


def _sweep_rollout_fn(policy: ParamPolicy, env, num_episodes: int, max_steps: int,
                      keep_traj: bool, axes: Any):
    """Returns rollout(key, args) -> (returns [S, N], lengths [S, N], Trajectories | None with
    [S, N, ...] leaves): S sweep values x N episodes as S * N episodes of one loop. Every sweep
    value runs the same N episode keys (the same initial states and sampling noise), so the
    differences between values are the values' effect alone."""
    n = num_episodes

    def rollout(key: jax.Array, args: Any):
        s = _sweep_size(args, axes)
        k_reset, k_init, k_act = jax.random.split(key, 3)
        tile = lambda k: jnp.tile(k, (s, 1))
        keys_at = lambda t: (t, tile(jax.random.split(jax.random.fold_in(k_act, t), n)))
        # Episode e = v * N + i runs sweep value v: the swept leaves repeated N times each.
        repeat = lambda sub: jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), sub)
        per_episode = jax.tree.map(lambda axis, sub: sub if axis is None else repeat(sub),
                                   axes, args, is_leaf=lambda x: x is None)
        returns, lengths, traj = _run_episodes(
            policy, env, tile(jax.random.split(k_reset, n)), tile(jax.random.split(k_init, n)),
            keys_at, jnp.arange(max_steps), keep_traj, lambda t: None, per_episode, axes)
        unflatten = lambda x: jnp.reshape(x, (s, n) + x.shape[1:])
        return unflatten(returns), unflatten(lengths), jax.tree.map(unflatten, traj)

    return rollout


def _progress_reporter(progress: Callable[[int, int], None] | None, max_steps: int
                       ) -> Callable[[jax.Array], None]:
    """report(t) inside the loop: progress(t + 1, max_steps) on the host about 50 times per
    rollout (a `jax.debug.callback` under `lax.cond`); nothing at all when progress is None."""
    if progress is None:
        return lambda t: None
    every = max(1, max_steps // 50)

    def on_host(t) -> None:
        progress(int(t) + 1, max_steps)

    def report(t: jax.Array) -> None:
        due = ((t + 1) % every == 0) | (t + 1 == max_steps)
        jax.lax.cond(due, lambda: jax.debug.callback(on_host, t), lambda: None)

    return report


def _scores(env_name: str, returns: np.ndarray) -> np.ndarray:
    try:
        canonical_env_name(env_name)
    except ValueError:
        return np.full_like(returns, np.nan)
    return normalized_score(env_name, returns)


def _checked_steps(env, num_episodes: int, max_steps: int | None) -> int:
    """max_steps (default: the env's episode length), after checking both sizes are >= 1."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    max_steps = env.episode_length if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return max_steps


def _result(env_name: str, returns, lengths, traj, backend: str) -> EvalResult:
    """EvalResult of per-episode returns / lengths: normalised scores, mean, standard error."""
    returns_np = np.asarray(returns, np.float64)
    scores = _scores(env_name, returns_np)
    stderr = float(np.std(scores, ddof=1) / np.sqrt(len(scores))) if len(scores) > 1 else 0.0
    return EvalResult(returns_np, np.asarray(lengths), scores, float(np.mean(scores)), stderr,
                      backend, traj)


def make_evaluate(policy: Policy | ParamPolicy, env, num_episodes: int, *,
                  max_steps: int | None = None, backend: str = "auto",
                  return_trajectories: bool = False,
                  devices: Sequence[jax.Device] | str | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  stop_when_done: bool = True) -> Callable[..., EvalResult]:
    """Builds (and jits once) evaluate_fn(key, args=()) -> EvalResult; reuse it to avoid
    recompiles. `args` is the ParamPolicy's argument (a Policy takes none): a traced argument of
    the compiled rollout, so new values of the same shapes do not compile again.

    devices: None (one device, the default), "all" or a sequence of devices to shard the
    episodes over (see the module docstring).
    progress: optional host callback progress(steps_done, max_steps), called from inside the
    jitted loop about 50 times per rollout (possibly out of order); results are unchanged.
    Single-device path only for now (ignored with `devices`).
    stop_when_done: the rollout stops once every episode has ended (the default; the same
    returns and lengths); False runs all max_steps steps, for benchmarks that time a fixed
    number of steps.
    evaluate_fn.precompile(key) -> seconds: compiles ahead of time (one device or sharded), so
    that the next call times the rollout alone.
    """
    if devices is not None:
        return _make_sharded_evaluate(policy, env, num_episodes, max_steps=max_steps,
                                      backend=backend, return_trajectories=return_trajectories,
                                      devices=devices, stop_when_done=stop_when_done)
    max_steps = _checked_steps(env, num_episodes, max_steps)
    physics = _auto_backend(backend, env, num_episodes)
    env = _with_backend(env, physics)
    rollout = jax.jit(_rollout_fn(policy, env, num_episodes, max_steps, return_trajectories,
                                  progress, stop_when_done))
    name = getattr(env, "name", "")

    run_rollout = rollout  # the jitted function, or its ahead-of-time executable once compiled

    needs_args = isinstance(policy, ParamPolicy)

    def evaluate_fn(key: jax.Array, args: Any = ()) -> EvalResult:
        if needs_args and isinstance(args, tuple) and not args:
            raise ValueError("a ParamPolicy's evaluate_fn needs its args: evaluate_fn(key, args)")
        returns, lengths, traj = run_rollout(key, args)
        return _result(name, returns, lengths, traj, physics)

    def precompile(key: jax.Array, args: Any = ()) -> float:
        """Compiles the rollout ahead of time; returns the seconds it took. A timed call after
        it measures execution alone, so a long rollout need not run twice to be timed."""
        nonlocal run_rollout
        start = time.perf_counter()
        run_rollout = rollout.lower(key, args).compile()
        return time.perf_counter() - start

    evaluate_fn.precompile = precompile
    return evaluate_fn


def make_sweep_evaluate(policy: ParamPolicy, env, num_episodes: int, axes: Any, *,
                        max_steps: int | None = None, backend: str = "auto",
                        return_trajectories: bool = False
                        ) -> Callable[[jax.Array, Any], list[EvalResult]]:
    """Builds sweep_fn(key, args) -> [EvalResult per sweep value]: a batch of S policy arguments
    evaluated in ONE compiled rollout of S x num_episodes episodes (one device).

    axes: a prefix of `args` (as jax.vmap's in_axes), 0 where the leaves carry the sweep on their
    leading axis (size S), None where they are shared; e.g. for a Decision Stack's PlannerInputs
    with target_return of shape [S]: `inputs.replace(params=None, normalizers=None,
    target_return=0, controls=None)`. Every sweep value runs the same episode keys (the same
    initial states and sampling noise). Compiles once per S and shapes.
    """
    policy = as_param_policy(policy)
    max_steps = _checked_steps(env, num_episodes, max_steps)
    name = getattr(env, "name", "")
    rollouts: dict[int, tuple[str, Callable]] = {}

    def sweep_fn(key: jax.Array, args: Any) -> list[EvalResult]:
        s = _sweep_size(args, axes)
        if s not in rollouts:  # the physics backend depends on the number of episodes run
            physics = _auto_backend(backend, env, s * num_episodes)
            fn = _sweep_rollout_fn(policy, _with_backend(env, physics), num_episodes, max_steps,
                                   return_trajectories, axes)
            rollouts[s] = (physics, jax.jit(fn))
        physics, rollout = rollouts[s]
        returns, lengths, traj = rollout(key, args)
        returns, lengths = np.asarray(returns), np.asarray(lengths)
        return [_result(name, returns[v], lengths[v],
                        None if traj is None else jax.tree.map(lambda x: x[v], traj), physics)
                for v in range(s)]

    return sweep_fn


def evaluate(policy: Policy, env, num_episodes: int, key: jax.Array, *,
             max_steps: int | None = None, backend: str = "auto",
             return_trajectories: bool = False,
             devices: Sequence[jax.Device] | str | None = None) -> EvalResult:
    """Runs `num_episodes` episodes of `policy` in `env` in one jitted loop.

    backend: "auto" | "mjx" | "cpu" (see module docstring). max_steps defaults to
    env.episode_length. devices: None (one device) | "all" | a sequence of devices to shard
    the episodes over. Returns per-episode returns / lengths / normalised scores, their
    mean and standard error, and optionally the trajectories.
    """
    fn = make_evaluate(policy, env, num_episodes, max_steps=max_steps, backend=backend,
                       return_trajectories=return_trajectories, devices=devices)
    return fn(key)


# ---------------------------------------------------------------------------------------------
# Episodes sharded over several devices (`devices=`; module docstring)

EPISODE_AXIS = "episodes"


def resolve_devices(devices: Sequence[jax.Device] | str | None) -> list[jax.Device] | None:
    """None -> None; "all" -> jax.devices(); a sequence -> its devices (non-empty, distinct)."""
    if devices is None:
        return None
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f'devices must be None, "all" or a sequence of jax.Device, '
                             f'got {devices!r}')
        return list(jax.devices())
    devices = list(devices)
    if not devices:
        raise ValueError("devices must not be empty (pass None for the default device)")
    bad = [d for d in devices if not isinstance(d, jax.Device)]
    if bad:
        raise ValueError(f"devices must be jax.Device objects, got {bad[0]!r}")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices must be distinct, got {devices}")
    return devices


def sharded_backend(backend: str, num_devices: int) -> str:
    """The physics backend of a run over `num_devices` > 1 devices: "mjx" (see module docstring)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "cpu":
        raise ValueError(
            f"backend='cpu' steps MuJoCo C on the host through one callback, so sharding it "
            f"over {num_devices} devices gains nothing; pass backend='mjx' (or 'auto') to shard, "
            f"or devices=None to run the cpu backend")
    return "mjx"


def padded_episodes(num_episodes: int, num_devices: int) -> int:
    """The smallest multiple of `num_devices` >= `num_episodes` (the episodes actually run)."""
    return -(-num_episodes // num_devices) * num_devices


def _episode_keys_fn(num_episodes: int, padded: int, max_steps: int):
    """keys(key) -> (reset [P], init [P], step [P, T]) keys, P = `padded`.

    The first `num_episodes` rows are the keys the single-device rollout draws (same splits,
    same fold_in per step); the padding rows repeat the first episodes' keys.
    """
    n = num_episodes

    def keys(key: jax.Array):
        k_reset, k_init, k_act = jax.random.split(key, 3)
        per_step = jax.vmap(lambda t: jax.random.split(jax.random.fold_in(k_act, t), n))(
            jnp.arange(max_steps))
        out = (jax.random.split(k_reset, n), jax.random.split(k_init, n),
               jnp.swapaxes(per_step, 0, 1))
        rows = jnp.arange(padded) % n
        return jax.tree.map(lambda x: x[rows], out)

    return keys


def _local_rollout_fn(policy: Policy | ParamPolicy, env, max_steps: int, keep_traj: bool,
                      stop_when_done: bool = True):
    """rollout(reset_keys [M], init_keys [M], step_keys [M, T], args) -> (returns [M],
    lengths [M], Trajectories | None): the single-device loop on one device's M episodes, its
    keys given instead of drawn, the policy's args replicated."""
    policy = as_param_policy(policy)

    def rollout(reset_keys: jax.Array, init_keys: jax.Array, step_keys: jax.Array,
                args: Any = ()):
        xs = (jnp.arange(max_steps), jnp.swapaxes(step_keys, 0, 1))
        return _run_episodes(policy, env, reset_keys, init_keys, lambda x: x, xs, keep_traj,
                             lambda t: None, args, stop_when_done=stop_when_done)

    return rollout


class RolloutProgram(NamedTuple):
    """The jittable rollout behind make_evaluate, for callers that compile ahead of time or
    count traces (benchmarks/evaluate.py).

    prepare(key) -> args of fn: (key,) on one device; on several, the episode keys placed with
      NamedSharding(mesh, P("episodes")) (a jitted function). For a ParamPolicy,
      prepare(key, policy_args) -> the same followed by policy_args (replicated on a mesh).
    fn(*args) -> (returns [P], lengths [P], Trajectories | None): pure, not jitted.
    in_shardings, out_shardings: for jax.jit (None on one device).
    padded: P, the episodes run (num_episodes rounded up to a multiple of num_devices; the
      first num_episodes are the single-device run's).
    """

    prepare: Callable[[jax.Array], tuple]
    fn: Callable
    in_shardings: Any
    out_shardings: Any
    padded: int
    num_devices: int
    backend: str

    def jit(self, wrap: Callable[[Callable], Callable] | None = None) -> Callable:
        """jax.jit of fn (wrapped first by `wrap`, e.g. a trace counter) with its shardings."""
        fn = self.fn if wrap is None else wrap(self.fn)
        if self.in_shardings is None:
            return jax.jit(fn)
        return jax.jit(fn, in_shardings=self.in_shardings, out_shardings=self.out_shardings)


def rollout_program(policy: Policy | ParamPolicy, env, num_episodes: int, *,
                    max_steps: int | None = None,
                    backend: str = "auto", return_trajectories: bool = False,
                    devices: Sequence[jax.Device] | str | None = None,
                    stop_when_done: bool = True) -> RolloutProgram:
    """The rollout of make_evaluate(...) with the same arguments (module docstring for the
    device rules), as a RolloutProgram."""
    devices = resolve_devices(devices)
    max_steps = _checked_steps(env, num_episodes, max_steps)
    if devices is None or len(devices) == 1:
        physics = _auto_backend(backend, env, num_episodes)
        fn = _rollout_fn(policy, _with_backend(env, physics), num_episodes, max_steps,
                         return_trajectories, stop_when_done=stop_when_done)
        device = None if devices is None else devices[0]
        place = (lambda x: x) if device is None else (lambda x: jax.device_put(x, device))
        prepare = lambda key, *policy_args: tuple(place(x) for x in (key,) + policy_args)
        return RolloutProgram(prepare, fn, None, None, num_episodes, 1, physics)
    physics = sharded_backend(backend, len(devices))
    env = _with_backend(env, physics)
    mesh = Mesh(np.asarray(devices), (EPISODE_AXIS,))
    padded = padded_episodes(num_episodes, mesh.size)
    spec = PartitionSpec(EPISODE_AXIS)
    sharding = NamedSharding(mesh, spec)
    keys_fn = jax.jit(_episode_keys_fn(num_episodes, padded, max_steps), out_shardings=sharding)
    # A ParamPolicy's args (weights, settings) are replicated on every device.
    with_args = isinstance(policy, ParamPolicy)
    replicated = NamedSharding(mesh, PartitionSpec())
    in_specs = (spec, spec, spec) + ((PartitionSpec(),) if with_args else ())
    in_shardings = (sharding, sharding, sharding) + ((replicated,) if with_args else ())

    def prepare(key, *policy_args):
        return keys_fn(key) + tuple(jax.device_put(a, replicated) for a in policy_args)

    # check_vma off: MJX's internals are not all annotated for shard_map's varying-axis checks;
    # nothing here communicates across devices, so every output is per-device by construction.
    local = jax.shard_map(_local_rollout_fn(policy, env, max_steps, return_trajectories,
                                            stop_when_done),
                          mesh=mesh, in_specs=in_specs, out_specs=spec, check_vma=False)
    return RolloutProgram(prepare, local, in_shardings, sharding, padded, mesh.size, physics)


def _make_sharded_evaluate(policy: Policy, env, num_episodes: int, *, max_steps: int | None,
                           backend: str, return_trajectories: bool,
                           devices: Sequence[jax.Device] | str, stop_when_done: bool = True
                           ) -> Callable[[jax.Array], EvalResult]:
    """make_evaluate with `devices` given (module docstring)."""
    devices = resolve_devices(devices)
    if len(devices) == 1:
        return _on_device(make_evaluate(policy, env, num_episodes, max_steps=max_steps,
                                        backend=backend,
                                        return_trajectories=return_trajectories,
                                        stop_when_done=stop_when_done), devices[0])
    program = rollout_program(policy, env, num_episodes, max_steps=max_steps, backend=backend,
                              return_trajectories=return_trajectories, devices=devices,
                              stop_when_done=stop_when_done)
    rollout = program.jit()
    run_rollout = rollout  # the jitted function, or its ahead-of-time executable once compiled
    name = getattr(env, "name", "")
    n = num_episodes

    def evaluate_fn(key: jax.Array, *policy_args) -> EvalResult:
        returns, lengths, traj = run_rollout(*program.prepare(key, *policy_args))
        # The padding episodes (if any) are dropped here.
        if traj is not None and program.padded != n:
            traj = jax.tree.map(lambda x: x[:n], traj)
        return _result(name, np.asarray(returns)[:n], np.asarray(lengths)[:n], traj,
                       program.backend)

    def precompile(key: jax.Array, *policy_args) -> float:
        """As the single-device path's: compiles the sharded rollout ahead of time."""
        nonlocal run_rollout
        start = time.perf_counter()
        run_rollout = rollout.lower(*program.prepare(key, *policy_args)).compile()
        return time.perf_counter() - start

    evaluate_fn.precompile = precompile
    return evaluate_fn


def _on_device(evaluate_fn: Callable[[jax.Array], EvalResult], device: jax.Device
               ) -> Callable[[jax.Array], EvalResult]:
    """evaluate_fn run on `device` (the single-device path on a chosen device)."""

    def run(key: jax.Array, *policy_args) -> EvalResult:
        with jax.default_device(device):
            return evaluate_fn(*jax.device_put((key,) + policy_args, device))

    def precompile(key: jax.Array, *policy_args) -> float:
        with jax.default_device(device):
            return evaluate_fn.precompile(*jax.device_put((key,) + policy_args, device))

    run.precompile = precompile
    return run


__all__ = ["BACKENDS", "EPISODE_AXIS", "EvalResult", "HOST_PHYSICS_MAX_SEEDS", "ParamPolicy",
           "Policy", "RolloutProgram", "Trajectories", "as_param_policy", "choose_backend",
           "evaluate", "make_evaluate", "make_sweep_evaluate", "padded_episodes",
           "resolve_devices", "rollout_program", "sharded_backend"]
