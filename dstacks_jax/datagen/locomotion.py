"""D4RL-style locomotion datasets by seeded rollouts of stored behaviour policies.

Batched: `num_envs` continuous streams (vmap) stepped by one compiled `lax.scan` per chunk. In a
stream, episodes follow each other: an episode ends with terminals=True when the env terminates
(hopper / walker2d fall) or with timeouts=True at `max_episode_steps` (1000), the time limit
winning when both happen on the same step, as in D4RL's collection script; the env is then
reset. The last, unfinished episode of each stream gets timeouts=True (it was truncated).
Recorded per step: observations o_t (before the action), actions a_t, rewards r(o_t, a_t).

Kinds (the policies come from `behaviour.json` + `.msgpack` files, see behaviour.py):
  random: uniform actions in [-1, 1]^act_dim (D4RL used a randomly initialised policy network);
  medium / expert: the stored medium / expert SAC policy, actions sampled from its
    tanh-Gaussian (D4RL's files store the sampled actions' log-probs) unless deterministic;
  medium-replay: the learner's snapshots in order, snapshot k for the env steps it collected
    during training. An approximation of the learner's replay buffer: during training the
    policy changed after every gradient step, here it is frozen between snapshots, and our
    streams (num_envs of them, continuing across snapshots) replace the learner's own envs;
  medium-expert: the medium dataset of num_steps / 2 steps followed by the expert one of the
    same size and seed, so it equals concatenating the two (D4RL's recipe).

Stream i of a kind has key s_i = fold_in(fold_in(PRNGKey(seed), KIND_IDS[kind]), i); its
first reset uses split(s_i)[0], its step t fold_in(split(s_i)[1], t) (action noise, reset).
So a stream does not depend on num_envs or chunk_steps.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import math
import os
import platform
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dstacks_jax.data.episodes import Episodes
from dstacks_jax.data.hdf5 import write_d4rl_hdf5_atomic
from dstacks_jax.datagen import policy_files as pf
from dstacks_jax.datagen.locomotion_settings import (
    LOCOMOTION_DEFAULT_STEPS,
    LocomotionGenConfig,
    as_locomotion_config,
    repo_root,
)
from dstacks_jax.envs import make
from dstacks_jax.envs.scores import normalized_score

Progress = Callable[[int, int], None]  # (steps done, total steps) -> None
KIND_IDS = {"random": 0, "medium": 1, "medium-replay": 2, "medium-expert": 3, "expert": 4}
_VERSIONED = ("jax", "jaxlib", "flax", "mujoco", "mujoco-mjx", "brax", "numpy", "h5py")


class StepRecord(NamedTuple):
    """One env step: observation [obs_dim], action [act_dim], reward [], terminal [] bool,
    timeout [] bool."""

    observation: jax.Array
    action: jax.Array
    reward: jax.Array
    terminal: jax.Array
    timeout: jax.Array


# ------------------------------------------------------------------------------------ rollouts
def make_action_fn(uniform: bool, deterministic: bool, act_dim: int):
    """act(params, obs [obs_dim], key) -> action [act_dim]; params unused when uniform."""
    if uniform:
        return lambda params, obs, key: jax.random.uniform(key, (act_dim,), minval=-1.0,
                                                           maxval=1.0)
    return lambda params, obs, key: pf.policy_action(params, obs, key, deterministic)


def make_locomotion_rollout(env, act: Callable, max_episode_steps: int):
    """Factory of the batched generator's two pure functions.

    init(stream_keys: [N] keys) -> carry (env states, steps into the current episode).
    run_chunk(carry, params, stream_keys, start_step [] int32, length: static int) ->
      (carry, StepRecord with leaves [length, N, ...]). params: the policy pytree (traced, so
      medium, expert and every snapshot share one compiled program).
    """

    def init_one(stream_key):
        return env.reset(jax.random.split(stream_key)[0]), jnp.zeros((), jnp.int32)

    def step_one(carry, params, stream_key, t):
        state, ep_step = carry
        step_key = jax.random.fold_in(jax.random.split(stream_key)[1], t)
        k_act, k_reset = jax.random.split(step_key)
        obs = state.obs
        action = act(params, obs, k_act)
        nxt = env.step(state, action)
        ep_step = ep_step + 1
        timeout = ep_step >= max_episode_steps
        terminal = (nxt.done > 0) & ~timeout  # the time limit wins, as in D4RL
        record = StepRecord(obs, action, nxt.reward, terminal, timeout)
        ended = terminal | timeout
        fresh = env.reset(k_reset)
        state = jax.tree.map(lambda new, old: jnp.where(ended, new, old), fresh, nxt)
        return (state, jnp.where(ended, 0, ep_step)), record

    step_batch = jax.vmap(step_one, in_axes=(0, None, 0, None))

    @jax.jit
    def init(stream_keys):
        return jax.vmap(init_one)(stream_keys)

    def run_chunk(carry, params, stream_keys, start_step, length: int):
        def body(c, t):
            return step_batch(c, params, stream_keys, t)
        return jax.lax.scan(body, carry, start_step + jnp.arange(length, dtype=jnp.int32))

    return init, jax.jit(run_chunk, static_argnames="length")


@functools.lru_cache(maxsize=8)
def _compiled(env_name: str, physics: str, uniform: bool, deterministic: bool,
              max_episode_steps: int):
    """(env, init, run_chunk), cached per program: jit's cache is keyed on the function object,
    which each factory call makes anew, and compiling costs seconds (MJX: tens of seconds)."""
    env = make(env_name, physics=physics)
    act = make_action_fn(uniform, deterministic, env.action_size)
    return (env,) + make_locomotion_rollout(env, act, max_episode_steps)


def _device_context(physics: str):
    """physics='cpu' runs policy and bookkeeping on the CPU device too (no TF32 matmuls of an
    accelerator), so a dataset does not depend on the machine's accelerator."""
    if physics == "cpu":
        return jax.default_device(jax.devices("cpu")[0])
    return contextlib.nullcontext()


def _stream_keys(seed: int, kind: str, num_envs: int) -> jax.Array:
    kind_key = jax.random.fold_in(jax.random.PRNGKey(seed), KIND_IDS[kind])
    return jax.vmap(lambda i: jax.random.fold_in(kind_key, i))(jnp.arange(num_envs))


def rollout_segments(cfg: LocomotionGenConfig, kind: str,
                     segments: list[tuple[Any, int]], uniform: bool = False,
                     progress: Progress | None = None,
                     progress_offset: int = 0, progress_total: int | None = None
                     ) -> dict[str, np.ndarray]:
    """Runs the streams through `segments` [(policy params or None, steps)] in order, each for
    ceil(steps / num_envs) steps per stream, streams continuing across segments. Returns flat
    env-major arrays cut to sum(steps) rows (keys: StepRecord fields)."""
    env, init, run_chunk = _compiled(cfg.env_name, cfg.physics, uniform, cfg.deterministic,
                                     cfg.max_episode_steps)
    total = sum(n for _, n in segments)
    progress_total = total if progress_total is None else progress_total
    keys = _stream_keys(cfg.seed, kind, cfg.num_envs)
    carry = init(keys)
    parts, t, done = [], 0, 0
    for params, steps in segments:
        per_env = math.ceil(steps / cfg.num_envs)
        params = () if params is None else jax.tree.map(jnp.asarray, params)
        remaining = per_env
        while remaining > 0:
            length = min(cfg.chunk_steps, remaining)
            carry, rec = run_chunk(carry, params, keys, jnp.int32(t), length=length)
            parts.append(jax.tree.map(np.asarray, rec))
            t += length
            remaining -= length
            if progress is not None:
                done = min(done + length * cfg.num_envs, total)
                progress(progress_offset + done, progress_total)
    records = {k: np.concatenate([getattr(p, k) for p in parts]) for k in StepRecord._fields}
    return _flatten_streams(records, total)


def _flatten_streams(records: Mapping[str, np.ndarray], num_steps: int) -> dict[str, np.ndarray]:
    """[T, N, ...] streams -> [num_steps, ...] env after env; each stream's (and the cut
    dataset's) last row gets timeout=True unless that episode already ended."""
    steps_per_env = records["reward"].shape[0]
    flat = {k: np.swapaxes(v, 0, 1).reshape((-1,) + v.shape[2:])[:num_steps]
            for k, v in records.items()}
    cut = np.zeros(num_steps, bool)
    cut[steps_per_env - 1::steps_per_env] = True
    cut[-1] = True
    flat["timeout"] = flat["timeout"] | (cut & ~flat["terminal"])
    return flat


# ---------------------------------------------------------------------------------- generation
def _library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _VERSIONED + ("dstacks_jax",):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def _policy_meta(info: Mapping, name: str, policy_dir: str, deterministic: bool) -> dict:
    entry = info["policies"][name]
    mode = "deterministic" if deterministic else "stochastic"
    path = os.path.join(policy_dir, entry["file"])
    return {"file": entry["file"], "sha256": pf.file_sha256(path),
            "training_env_steps": entry["env_steps"],
            "normalized_score": entry.get("scores", {}).get(mode, {}).get("mean"),
            "scores": entry.get("scores", {})}


def _replay_segments(info: Mapping, snapshots: list, num_steps: int) -> list[tuple[Any, int]]:
    """[(snapshot params, steps)] from behaviour.json's replay entry; num_steps > 0 rescales."""
    counts = [int(s["num_steps"]) for s in info["replay"]["segments"]]
    if len(counts) != len(snapshots):
        raise ValueError(f"replay: behaviour.json lists {len(counts)} segments but the snapshot "
                         f"file holds {len(snapshots)}")
    if not counts or sum(counts) == 0:
        raise ValueError("replay: no snapshots before medium were recorded; medium-replay "
                         "cannot be generated from this policy directory")
    if num_steps:
        scaled = np.floor(np.cumsum(counts) * num_steps / sum(counts)).astype(int)
        counts = list(np.diff(np.concatenate([[0], scaled])))
    return [(p, int(n)) for p, n in zip(snapshots, counts) if n > 0]


def _episode_stats(env_name: str, rewards: np.ndarray, ends: np.ndarray,
                   complete: np.ndarray) -> dict:
    """Returns of the episodes ending at rows `ends` whose flag `complete` (terminal or time
    limit, not a cut) is set."""
    starts = np.concatenate([[0], ends[:-1] + 1])
    cums = np.concatenate([[0.0], np.cumsum(rewards, dtype=np.float64)])
    returns = (cums[ends + 1] - cums[starts])[complete]
    if returns.size == 0:
        return {"num_complete_episodes": 0}
    return {"num_complete_episodes": int(returns.size),
            "return_mean": float(returns.mean()), "return_std": float(returns.std()),
            "normalized_score_mean": float(normalized_score(env_name, float(returns.mean())))}


def generate_locomotion(config: LocomotionGenConfig | Mapping | Any,
                        progress: Progress | None = None) -> Episodes:
    """Generates the dataset `config` names (see LocomotionGenConfig); config: a
    LocomotionGenConfig, ConfigDict or dict. progress(steps_done, num_steps) after each chunk.

    Metadata: generator config, seed, physics, library versions, the behaviour policies'
    files (sha256), training env steps and normalised scores, the dataset's own episode returns.
    Raises FileNotFoundError when the policy files are missing (random needs none).
    """
    cfg = as_locomotion_config(config)
    kind, policy_dir = cfg.kind, cfg.resolved_policy_dir
    meta: dict[str, Any] = {}
    with _device_context(cfg.physics):
        if kind == "random":
            n = cfg.num_steps or LOCOMOTION_DEFAULT_STEPS[kind]
            flat = rollout_segments(cfg, kind, [(None, n)], uniform=True, progress=progress)
            meta["behaviour_policy"] = "uniform random actions in [-1, 1]"
        else:
            info = pf.load_info(policy_dir)
            if info["env_name"] != cfg.env_name:
                raise ValueError(f"policy_dir: {policy_dir} holds policies for "
                                 f"{info['env_name']!r}, config env_name is {cfg.env_name!r}")
            flat, meta = _policy_rollouts(cfg, info, policy_dir, progress)
    ends = np.flatnonzero(flat["terminal"] | flat["timeout"])
    stats = _episode_stats(cfg.env_name, flat["reward"], ends,
                           complete=_complete_ends(flat, ends, cfg.max_episode_steps))
    metadata = {
        "env_name": cfg.env_name, "dataset": cfg.dataset_name, "kind": kind,
        "generator": "dstacks_jax.datagen.locomotion (behaviour-policy rollouts)",
        "generator_config": cfg.to_dict(), "seed": cfg.seed, "physics": cfg.physics,
        "policy_dir": _recorded_policy_dir(cfg), "library_versions": _library_versions(),
        "terminals_note": "terminals: env termination; timeouts: 1000-step limit or a cut "
                          "stream (time limit wins on the same step)",
        **meta, "dataset_stats": stats,
    }
    return Episodes.from_flat(flat["observation"], flat["action"], flat["reward"],
                              flat["terminal"], flat["timeout"], metadata=metadata,
                              source=f"generate_locomotion({cfg.dataset_name})")


def _complete_ends(flat: Mapping[str, np.ndarray], ends: np.ndarray, limit: int) -> np.ndarray:
    """Which episode ends are real (terminal, or a time limit after `limit` steps)."""
    starts = np.concatenate([[0], ends[:-1] + 1])
    return flat["terminal"][ends] | ((ends - starts + 1) >= limit)


def _recorded_policy_dir(cfg: LocomotionGenConfig) -> str:
    """The policy folder as the file records it: the committed policies by their place in the
    project, not by this checkout's absolute path, so that the same generation in two checkouts
    writes the same bytes (the policies themselves are identified by their sha256)."""
    if cfg.policy_dir:
        return cfg.policy_dir
    return os.path.relpath(cfg.resolved_policy_dir, repo_root())


def _policy_rollouts(cfg: LocomotionGenConfig, info: Mapping, policy_dir: str,
                     progress: Progress | None) -> tuple[dict[str, np.ndarray], dict]:
    kind = cfg.kind
    if kind in ("medium", "expert"):
        n = cfg.num_steps or LOCOMOTION_DEFAULT_STEPS[kind]
        params = pf.load_policy(os.path.join(policy_dir, pf.POLICY_FILES[kind]))
        flat = rollout_segments(cfg, kind, [(params, n)], progress=progress)
        return flat, {"behaviour_policy": _policy_meta(info, kind, policy_dir,
                                                       cfg.deterministic)}
    if kind == "medium-expert":
        n = (cfg.num_steps or LOCOMOTION_DEFAULT_STEPS[kind]) // 2
        parts, metas = [], {}
        for i, part in enumerate(("medium", "expert")):
            params = pf.load_policy(os.path.join(policy_dir, pf.POLICY_FILES[part]))
            parts.append(rollout_segments(cfg, part, [(params, n)], progress=progress,
                                          progress_offset=i * n, progress_total=2 * n))
            metas[part] = _policy_meta(info, part, policy_dir, cfg.deterministic)
        flat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        parts_rows = {"medium": [0, n], "expert": [n, 2 * n]}
        return flat, {"behaviour_policy": metas, "parts": parts_rows}
    # medium-replay
    path = os.path.join(policy_dir, info["replay"]["file"])
    segments = _replay_segments(info, pf.load_snapshots(path), cfg.num_steps)
    flat = rollout_segments(cfg, kind, segments, progress=progress)
    meta = {"behaviour_policy": {
        "file": info["replay"]["file"], "sha256": pf.file_sha256(path),
        "segments": [{"snapshot": i, "num_steps": n} for i, (_, n) in enumerate(segments)],
        "medium": _policy_meta(info, "medium", policy_dir, cfg.deterministic),
        "note": "snapshot k collects the env steps the learner collected between snapshots k "
                "and k+1 (an approximation of its replay buffer, see locomotion.py)"}}
    return flat, meta


def locomotion_output_path(config: Any) -> str:
    """config.output, or (when empty) the registry's path `<data dir>/<env>-<kind>.hdf5`
    (`-<N>steps` when num_steps is not 0, `-seed<S>` when seed is not 0), where
    `load_dataset("<env>-<kind>", num_steps=N or None, seed=S)` finds it."""
    from dstacks_jax.datagen.registry import dataset_filename, default_data_dir

    out = config.get("output", "") if hasattr(config, "get") else ""
    if out:
        return os.path.expanduser(out)
    cfg = as_locomotion_config(config)
    return os.path.join(default_data_dir(), dataset_filename(
        cfg.dataset_name, cfg.num_steps or None, cfg.seed))


def write_locomotion(config: LocomotionGenConfig | Mapping | Any, path: str,
                     progress: Progress | None = None) -> Episodes:
    """Generates (generate_locomotion) and writes a D4RL-layout HDF5 file at `path`, via a
    temporary file so a crash leaves no partial file for a later lookup to find."""
    episodes = generate_locomotion(config, progress=progress)
    write_d4rl_hdf5_atomic(path, episodes)
    return episodes


# ----------------------------------------------------------------------------------- scoring
def score_policy(env_name: str, params: pf.PolicyParams, num_episodes: int, seed: int = 0,
                 deterministic: bool = False, physics: str = "cpu",
                 max_episode_steps: int = 1000) -> dict:
    """Normalised score of a stored policy over `num_episodes` full episodes, by the same
    rollout program as the datasets: {"mean", "stderr", "return_mean", "episodes"}."""
    with _device_context(physics):
        env, init, run_chunk = _compiled(env_name, physics, False, deterministic,
                                         max_episode_steps)
        keys = _stream_keys(seed, "expert", num_episodes)
        _, rec = run_chunk(init(keys), jax.tree.map(jnp.asarray, params), keys, jnp.int32(0),
                           length=max_episode_steps)
    rewards, ended = np.asarray(rec.reward), np.asarray(rec.terminal | rec.timeout)
    # Only each stream's first episode counts: mask steps after its first end.
    alive = np.cumsum(ended, axis=0) - ended == 0
    returns = (rewards * alive).sum(axis=0).astype(np.float64)
    scores = np.asarray(normalized_score(env_name, returns))
    stderr = float(scores.std(ddof=1) / np.sqrt(len(scores))) if len(scores) > 1 else 0.0
    return {"mean": float(scores.mean()), "stderr": stderr, "return_mean": float(returns.mean()),
            "episodes": int(num_episodes)}


__all__ = [
    "KIND_IDS", "StepRecord", "generate_locomotion", "locomotion_output_path", "make_action_fn",
    "make_locomotion_rollout",
    "rollout_segments", "score_policy", "write_locomotion",
]
