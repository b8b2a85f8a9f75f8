"""Behaviour policies for the locomotion datasets: brax SAC on our envs, with snapshots.

    python -m dstacks_jax.datagen.behaviour --env hopper --out results/behaviour/hopper

trains brax 0.14.2's SAC on `dstacks_jax.envs.make(env)` (our gymnasium-v5-equivalent env, not
brax's own hopper) and writes, in --out:

  expert.msgpack           the best snapshot (highest training-evaluation score);
  medium.msgpack           the medium snapshot (rule below);
  replay_snapshots.msgpack the snapshots before medium, in order (for medium-replay);
  behaviour.json           env, trainer, hyper-parameters, network, every snapshot's env steps
                           and score, the medium rule, final scores of medium / expert measured by
                           the dataset rollout program, sha256 of each file, run facts, versions.

Snapshots: brax's SAC has no parameter callback, but with `checkpoint_logdir` it saves
(normalizer, policy) params before every evaluation and then calls `progress_fn(step, metrics)`;
our progress_fn reads that checkpoint back (a temporary folder, deleted at the end), converts it
to our layout (policy_files.py) and records the evaluation's normalised score. Snapshot 0 is the
learner's initial policy, re-derived from the seed exactly as brax 0.14.2 derives it (tested:
with learning rate 0 the first checkpoint equals it), with the initial (identity) normaliser.

Medium rule (D4RL's "about 1/3 of the expert"): expert = the snapshot with the highest
evaluation score; target = medium_fraction (1/3) x the expert's score; medium = the snapshot whose
score is closest to the target among the locomoting snapshots up to the first locomoting one that
reaches it. Locomoting: a positive return of which the forward reward is at least half as large
a share as in the expert's return (`select_medium_expert` says why). Medium-replay: snapshot k
collected the env steps between snapshot k and k + 1 (the learner's policy during that interval
is approximated by its first snapshot); snapshots 0 .. medium-1 together collected everything
the learner gathered until medium. `--reselect DIR` applies the rule again to a written policy
directory (policies trained under an earlier rule), without retraining.

The run stops cleanly at `max_seconds` (checked after each snapshot) so one 10-minute GPU
command always ends with files written, whatever the machine's speed.

Physics: "cpu" (default) steps MuJoCo C on the host through our env's callback physics: on the
H100 it measured ~10,000 env steps/s for 64 envs (results/bench/bench_envs_gpu_cpupath.json)
while MJX needed ~64 ms per batched step at 1,024 envs (bench_envs_gpu_mjx.json), i.e. MJX is
far slower at SAC's 128 envs. "mjx" is available with --physics mjx.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import shutil
import sys
import tempfile
import time
from typing import Any, Callable

import numpy as np

from dstacks_jax.datagen import policy_files as pf
from dstacks_jax.datagen.compat import install_jax_device_put_shims
from dstacks_jax.datagen.locomotion_settings import LOCOMOTION_ENV_NAMES

TRAINERS = ("sac",)
Log = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class BehaviourTrainConfig:
    """brax SAC training of one env's behaviour policies (names as brax's `sac.train`).

    num_timesteps: env steps the trainer is asked for (the time budget may stop it earlier);
    snapshot_every: env steps between snapshots / evaluations; num_eval_envs: episodes per
    training evaluation (stochastic policy, as the data are); final_eval_episodes: episodes for
    the scores stored for medium and expert; max_seconds: wall-clock budget from the start
    (compilation included); medium_fraction: see the module docstring.
    """

    env_name: str = "hopper"
    trainer: str = "sac"
    num_timesteps: int = 3_000_000
    snapshot_every: int = 50_000
    num_envs: int = 128
    batch_size: int = 512
    grad_updates_per_step: int = 64
    reward_scaling: float = 30.0
    discounting: float = 0.997
    learning_rate: float = 6e-4
    min_replay_size: int = 8192
    max_replay_size: int = 1_048_576
    hidden_sizes: tuple[int, ...] = (256, 256)
    normalize_observations: bool = True
    num_eval_envs: int = 16
    episode_length: int = 1000
    seed: int = 0
    physics: str = "cpu"
    max_seconds: float = 400.0
    final_eval_episodes: int = 50
    medium_fraction: float = 1.0 / 3.0

    def __post_init__(self):
        if self.env_name not in LOCOMOTION_ENV_NAMES:
            raise ValueError(f"env_name: expected one of {list(LOCOMOTION_ENV_NAMES)}, "
                             f"got {self.env_name!r}")
        if self.trainer not in TRAINERS:
            raise ValueError(f"trainer: expected one of {list(TRAINERS)}, got {self.trainer!r}")
        if self.physics not in ("cpu", "mjx"):
            raise ValueError(f"physics: expected 'cpu' or 'mjx', got {self.physics!r}")
        for name in ("num_timesteps", "snapshot_every", "num_envs", "batch_size",
                     "grad_updates_per_step", "num_eval_envs", "episode_length",
                     "final_eval_episodes", "max_replay_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        if self.min_replay_size >= self.num_timesteps:
            raise ValueError(f"min_replay_size: must be < num_timesteps ({self.num_timesteps}), "
                             f"got {self.min_replay_size}")
        if self.snapshot_every > self.num_timesteps:
            raise ValueError(f"snapshot_every: must be <= num_timesteps ({self.num_timesteps}), "
                             f"got {self.snapshot_every}")
        if not 0.0 < self.medium_fraction < 1.0:
            raise ValueError(f"medium_fraction: expected a value in (0, 1), got "
                             f"{self.medium_fraction}")

    @property
    def num_evals(self) -> int:
        """brax's num_evals: one evaluation at step 0, then one per snapshot_every steps."""
        return self.num_timesteps // self.snapshot_every + 1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d


# brax's published SAC settings for hopper and walker2d (num_envs 128, lr 6e-4, discount 0.997,
# replay 2^20, min replay 8192; hopper: batch 512, 64 updates per step, reward scaling 30;
# walker2d: batch 128, 32 updates, scaling 5). brax publishes PPO (50M steps) for halfcheetah,
# far beyond one 10-minute command here; its SAC settings are ours: hopper's batch and update
# ratio, reward scaling 1 and discount 0.99 (its rewards are ~10x hopper's and never terminate).
_PAPER = {
    "hopper": dict(num_timesteps=3_000_000, snapshot_every=50_000),
    "walker2d": dict(num_timesteps=3_000_000, snapshot_every=50_000, batch_size=128,
                     grad_updates_per_step=32, reward_scaling=5.0),
    "halfcheetah": dict(num_timesteps=3_000_000, snapshot_every=50_000, reward_scaling=1.0,
                        discounting=0.99),
}
# A few hundred steps with a tiny network: the CPU test of the whole pipeline.
_TINY = dict(num_timesteps=384, snapshot_every=128, num_envs=8, batch_size=16,
             grad_updates_per_step=1, min_replay_size=32, max_replay_size=4096,
             hidden_sizes=(8, 8), num_eval_envs=2, episode_length=64, final_eval_episodes=2,
             max_seconds=float("inf"))
PRESETS = ("paper", "tiny")


def preset_config(env_name: str, preset: str = "paper", **overrides: Any) -> BehaviourTrainConfig:
    """The named preset for env_name, with overrides (BehaviourTrainConfig fields)."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {list(PRESETS)}, got {preset!r}")
    if env_name not in LOCOMOTION_ENV_NAMES:
        raise ValueError(f"env_name: expected one of {list(LOCOMOTION_ENV_NAMES)}, "
                         f"got {env_name!r}")
    values = dict(_PAPER[env_name]) if preset == "paper" else dict(_TINY)
    values.update(overrides)
    return BehaviourTrainConfig(env_name=env_name, **values)


# ---------------------------------------------------------------------------------- snapshots
@dataclasses.dataclass(frozen=True)
class Snapshot:
    """One policy taken during training: env_steps collected before it, its params (numpy),
    the training evaluation's mean return, normalised score and forward reward."""

    env_steps: int
    params: pf.PolicyParams
    eval_return: float
    eval_score: float
    eval_forward: float  # mean episode forward reward (the env's reward_forward metric)


MEDIUM_RULE = ("expert = highest-scoring trained snapshot; target = {f:.4f} x expert's score; "
               "medium = the locomoting snapshot closest to the target, among those up to the "
               "first locomoting one that reaches it; locomoting = positive return whose "
               "forward-reward share is >= half the expert's")


def select_medium_expert(scores: list[float], fraction: float,
                         forward: list[float] | None = None,
                         returns: list[float] | None = None) -> tuple[int, int]:
    """(medium index, expert index) by the module docstring's rule; `forward` and `returns`
    (each snapshot's episode forward reward and return) go together, and without them every
    snapshot counts as locomoting.

    Why locomoting: hopper and walker2d pay 1 per step for staying healthy, so a policy that
    just stands scores ~1000 (hopper: 31.8 normalised), a third of the expert's, without moving,
    and makes medium-replay the data of the first minutes of training only (measured: 58k
    steps). Why the closest rather than the first above the target: snapshots are tens of
    thousands of steps apart and hopper's score jumps between them (27.7 -> 75.6 in 20k steps,
    H200 run of 2026-12-13); the first above a third would be a policy at 86% of the expert's."""
    if not scores:
        raise ValueError("scores: no snapshots to choose from")
    if (forward is None) != (returns is None):
        raise ValueError("forward / returns: give both (the locomotion test needs both) or "
                         "neither")
    for name, values in (("forward", forward), ("returns", returns)):
        if values is not None and len(values) != len(scores):
            raise ValueError(f"{name}: expected {len(scores)} values (one per score), got "
                             f"{len(values)}")
    expert = int(np.argmax(scores))
    # min(): with a negative expert score the fraction would exceed it; the expert always
    # reaches the target and always locomotes, so a medium always exists.
    target = min(fraction * scores[expert], scores[expert])

    def locomotes(i: int) -> bool:
        if forward is None or i == expert:
            return True
        if returns[i] <= 0 or returns[expert] <= 0:
            return False
        return forward[i] / returns[i] >= 0.5 * forward[expert] / returns[expert]

    first_reaching = next(i for i in range(len(scores))
                          if locomotes(i) and scores[i] >= target)
    candidates = [i for i in range(first_reaching + 1) if locomotes(i)]
    medium = min(candidates, key=lambda i: abs(scores[i] - target))  # first of ties
    return medium, expert


def select_from_records(records: list[dict], fraction: float) -> tuple[int, int]:
    """(medium, expert) snapshot indices from behaviour.json's "snapshots" records (index 0 =
    the untrained policy, which the rule does not consider: it is never the expert, and medium
    only if every trained snapshot were worse, which the rule cannot produce)."""
    trained = records[1:]
    medium, expert = select_medium_expert(
        [s["eval_score"] for s in trained], fraction,
        [s["eval_forward_reward"] for s in trained], [s["eval_return"] for s in trained])
    return medium + 1, expert + 1


def replay_segments(steps: list[int], medium: int) -> list[dict[str, int]]:
    """Snapshot k < medium collected env steps [steps[k], steps[k + 1])."""
    return [{"snapshot": k, "env_steps_start": int(steps[k]),
             "num_steps": int(steps[k + 1] - steps[k])} for k in range(medium)]


def _initial_policy(network, seed: int, obs_dim: int) -> pf.PolicyParams:
    """The learner's initial policy params as brax 0.14.2's sac.train derives them from `seed`
    (PRNGKey(seed) -> split -> [0] -> split -> [0] (the global key) -> split -> [0]), with its
    initial normaliser (mean 0, std 1)."""
    import jax

    rng = jax.random.split(jax.random.PRNGKey(seed))[0]
    global_key = jax.random.split(rng)[0]
    key_policy = jax.random.split(global_key)[0]
    params = network.policy_network.init(key_policy)
    return pf.from_brax_params({"mean": np.zeros(obs_dim), "std": np.ones(obs_dim)}, params)


def _keep_metrics(env):
    """Our envs' step returns a fresh metrics dict; brax's EvalWrapper adds metrics['reward']
    before stepping, and its scan then needs the same keys back. This adapter merges the new
    metrics into the old dict so keys that wrappers added survive."""
    from brax.envs.base import Wrapper

    class KeepMetrics(Wrapper):
        def step(self, state, action):
            nxt = self.env.step(state, action)
            return nxt.replace(metrics={**state.metrics, **nxt.metrics})

    return KeepMetrics(env)


class _TimeBudgetReached(Exception):
    """Raised from progress_fn to stop brax's training loop at the wall-clock budget."""


def _versions() -> dict[str, str]:
    from dstacks_jax.datagen.locomotion import _library_versions

    return _library_versions()


def _device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}: {getattr(d, 'device_kind', str(d))}"


# ----------------------------------------------------------------------------------- training
def train_behaviour(cfg: BehaviourTrainConfig, out_dir: str, log: Log | None = None) -> dict:
    """Trains, selects medium / expert, scores them and writes the policy directory `out_dir`.

    log(line) receives progress lines (step, score, elapsed). Returns behaviour.json's content.
    """
    t0 = time.time()
    log = log or (lambda line: None)
    install_jax_device_put_shims()
    snapshots, stopped = _run_sac(cfg, log, t0)
    info = _write_policy_dir(cfg, snapshots, out_dir, stopped, t0, log)
    log(f"wrote {out_dir} in {time.time() - t0:.0f}s")
    return info


def _run_sac(cfg: BehaviourTrainConfig, log: Log, t0: float) -> tuple[list[Snapshot], bool]:
    """brax SAC with a snapshot per evaluation; returns (snapshots, stopped by time budget)."""
    import jax
    from brax.training import checkpoint as brax_checkpoint
    from brax.training.acme import running_statistics
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from dstacks_jax.envs import make
    from dstacks_jax.envs.scores import normalized_score

    env = _keep_metrics(make(cfg.env_name, physics=cfg.physics))
    factory = functools.partial(sac_networks.make_sac_networks,
                                hidden_layer_sizes=tuple(cfg.hidden_sizes))
    network = factory(env.observation_size, env.action_size,
                      preprocess_observations_fn=running_statistics.normalize)
    ckpt_dir = tempfile.mkdtemp(prefix="brax_sac_ckpt_")
    snapshots: list[Snapshot] = []

    def progress_fn(step: int, metrics: dict) -> None:
        ret = float(metrics.get("eval/episode_reward", float("nan")))
        forward = float(metrics.get("eval/episode_reward_forward", float("nan")))
        if not np.isfinite(forward):  # at the first evaluation, not after all the training
            raise RuntimeError("the training evaluation reported no finite "
                               "eval/episode_reward_forward: the medium rule needs the env's "
                               "reward_forward metric")
        if step == 0:
            params = _initial_policy(network, cfg.seed, env.observation_size)
        else:
            normalizer, policy = brax_checkpoint.load(os.path.join(ckpt_dir, f"{step:012d}"))
            params = pf.from_brax_params(normalizer, policy)
            shutil.rmtree(os.path.join(ckpt_dir, f"{step:012d}"), ignore_errors=True)
        score = float(normalized_score(cfg.env_name, ret))
        snapshots.append(Snapshot(int(step), params, ret, score, forward))
        elapsed = time.time() - t0
        log(f"step {step:>9,d}  return {ret:9.1f}  forward {forward:9.1f}  score {score:6.1f}  "
            f"elapsed {elapsed:6.0f}s")
        if elapsed > cfg.max_seconds:
            raise _TimeBudgetReached

    stopped = False
    try:
        # brax's trainers broadcast implicitly ([B, obs] - [obs] in the normaliser); callers
        # may run with jax_numpy_rank_promotion="raise" (our tests do).
        with jax.numpy_rank_promotion("allow"):
            _train_sac(sac, env, cfg, factory, progress_fn, ckpt_dir)
    except _TimeBudgetReached:
        stopped = True
        log(f"time budget of {cfg.max_seconds:.0f}s reached: stopping with "
            f"{len(snapshots)} snapshots")
    finally:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    if len(snapshots) < 2:
        raise RuntimeError(f"training produced {len(snapshots)} snapshot(s); need >= 2 (the "
                           f"initial policy and one trained one): raise max_seconds or lower "
                           f"snapshot_every")
    return snapshots, stopped


def _train_sac(sac, env, cfg: BehaviourTrainConfig, factory, progress_fn, ckpt_dir: str) -> None:
    sac.train(
        environment=env, num_timesteps=cfg.num_timesteps, episode_length=cfg.episode_length,
        num_envs=cfg.num_envs, num_eval_envs=cfg.num_eval_envs,
        learning_rate=cfg.learning_rate, discounting=cfg.discounting, seed=cfg.seed,
        batch_size=cfg.batch_size, num_evals=cfg.num_evals,
        normalize_observations=cfg.normalize_observations, max_devices_per_host=1,
        reward_scaling=cfg.reward_scaling, min_replay_size=cfg.min_replay_size,
        max_replay_size=cfg.max_replay_size, grad_updates_per_step=cfg.grad_updates_per_step,
        deterministic_eval=False, network_factory=factory, progress_fn=progress_fn,
        checkpoint_logdir=ckpt_dir)


def _write_policy_dir(cfg: BehaviourTrainConfig, snapshots: list[Snapshot], out_dir: str,
                      stopped: bool, t0: float, log: Log) -> dict:
    records = [{"index": i, "env_steps": s.env_steps, "eval_return": s.eval_return,
                "eval_forward_reward": s.eval_forward, "eval_score": s.eval_score}
               for i, s in enumerate(snapshots)]
    # Forward rewards are finite: checked as each snapshot was taken.
    medium, expert = select_from_records(records, cfg.medium_fraction)
    os.makedirs(out_dir, exist_ok=True)
    policies = {name: _save_and_score(cfg, out_dir, name, idx, snapshots[idx], log)
                for name, idx in (("expert", expert), ("medium", medium))}
    info = {
        "format": 1,
        "env_name": cfg.env_name,
        "trainer": "brax.training.agents.sac.train (brax 0.14.2)",
        "train_config": cfg.to_dict(),
        "network": {"kind": "brax make_sac_networks policy", "hidden_sizes": list(cfg.hidden_sizes),
                    "activation": "relu", "distribution": "tanh_normal", "min_std": pf.MIN_STD,
                    "obs_dim": snapshots[0].params.obs_dim,
                    "act_dim": snapshots[0].params.act_dim},
        "observation_normalizer": "brax running mean / std of the learner's observations "
                                  "(obs - mean) / std, stored in each policy (obs_mean, obs_std)",
        "evaluation_score_note": "training evaluations: brax Evaluator, stochastic policy, "
                                 f"{cfg.num_eval_envs} episodes; final scores: "
                                 "dstacks_jax.datagen.locomotion.score_policy, MuJoCo C physics",
        "medium_rule": MEDIUM_RULE.format(f=cfg.medium_fraction),
        "snapshots": records,
        "policies": policies,
        "replay": _save_replay(out_dir, [s.params for s in snapshots[:medium]],
                               [s.env_steps for s in snapshots[:medium + 1]]),
        "run": {"device": _device(), "wall_seconds": round(time.time() - t0, 1),
                "stopped_by_time_budget": stopped,
                "env_steps_reached": snapshots[-1].env_steps, "versions": _versions()},
    }
    _write_info(out_dir, info)
    return info


def _save_and_score(cfg: BehaviourTrainConfig, out_dir: str, name: str, index: int,
                    snapshot: Snapshot, log: Log) -> dict:
    """Writes policy `name` (medium / expert) and returns its behaviour.json record with final
    scores over cfg.final_eval_episodes (stochastic and deterministic actions)."""
    from dstacks_jax.datagen.locomotion import score_policy

    path = os.path.join(out_dir, pf.POLICY_FILES[name])
    pf.save_policy(path, snapshot.params)
    final = {mode: score_policy(cfg.env_name, snapshot.params, cfg.final_eval_episodes,
                                seed=cfg.seed + 1, deterministic=mode == "deterministic",
                                max_episode_steps=cfg.episode_length)
             for mode in ("stochastic", "deterministic")}
    log(f"{name}: snapshot {index} at {snapshot.env_steps:,} steps, score "
        f"{final['stochastic']['mean']:.1f} +- {final['stochastic']['stderr']:.1f} "
        f"(deterministic {final['deterministic']['mean']:.1f})")
    return {"file": pf.POLICY_FILES[name], "sha256": pf.file_sha256(path), "snapshot": index,
            "env_steps": snapshot.env_steps, "training_eval_score": snapshot.eval_score,
            "scores": final}


def _save_replay(out_dir: str, params: list[pf.PolicyParams], steps: list[int]) -> dict:
    """Writes the snapshots before medium (params[k] taken at steps[k]; steps[-1] = medium's)."""
    path = os.path.join(out_dir, pf.REPLAY_FILE)
    pf.save_snapshots(path, params)
    segments = replay_segments(steps, len(params))
    return {"file": pf.REPLAY_FILE, "sha256": pf.file_sha256(path), "segments": segments,
            "total_steps": int(sum(s["num_steps"] for s in segments))}


def _write_info(out_dir: str, info: dict) -> None:
    with open(os.path.join(out_dir, pf.INFO_FILE), "w") as fh:
        json.dump(info, fh, indent=2)


# ------------------------------------------------------------------------------- reselection
def reselect_medium(policy_dir: str, log: Log | None = None) -> dict:
    """Applies the current medium rule to a written policy directory, without retraining.

    The recorded snapshot scores decide; a new medium earlier than the recorded one is taken
    from replay_snapshots.msgpack (which holds every snapshot before the recorded medium) and
    scored as in training; medium-replay is cut to the snapshots before it. behaviour.json keeps
    the previous medium under "reselected". Returns the new behaviour.json content."""
    log = log or (lambda line: None)
    info = pf.load_info(policy_dir)
    where = os.path.join(policy_dir, pf.INFO_FILE)
    trained = info["snapshots"][1:]
    missing = [s["index"] for s in trained
               if "eval_forward_reward" not in s or "eval_return" not in s]
    if missing:
        raise ValueError(f"{where}: snapshots {missing} have no eval_forward_reward / "
                         f"eval_return; the medium rule needs both (retrain this env)")
    cfg = BehaviourTrainConfig(**{**info["train_config"],
                                  "hidden_sizes": tuple(info["train_config"]["hidden_sizes"])})
    medium, expert = select_from_records(info["snapshots"], cfg.medium_fraction)
    recorded = info["policies"]["medium"]["snapshot"]
    if expert != info["policies"]["expert"]["snapshot"]:
        raise ValueError(f"{where}: the recorded scores pick expert snapshot {expert}, the file "
                         f"records {info['policies']['expert']['snapshot']} (edited?)")
    rule = MEDIUM_RULE.format(f=cfg.medium_fraction)
    if medium > recorded:
        raise ValueError(f"{where}: the rule picks medium snapshot {medium}, later than the "
                         f"recorded {recorded}; only snapshots before {recorded} were kept: "
                         f"retrain this env")
    if medium < recorded:
        _reselect_earlier(policy_dir, info, cfg, medium, log)
    info["medium_rule"] = rule
    _write_info(policy_dir, info)
    log(f"{cfg.env_name}: medium snapshot {recorded} -> {medium}")
    return info


def _reselect_earlier(policy_dir: str, info: dict, cfg: BehaviourTrainConfig, medium: int,
                      log: Log) -> None:
    replay_path = os.path.join(policy_dir, pf.REPLAY_FILE)
    if pf.file_sha256(replay_path) != info["replay"]["sha256"]:
        raise ValueError(f"{replay_path}: sha256 differs from behaviour.json's record")
    kept = pf.load_snapshots(replay_path)
    snap = info["snapshots"][medium]
    chosen = Snapshot(snap["env_steps"], kept[medium], snap["eval_return"], snap["eval_score"],
                      snap["eval_forward_reward"])
    previous = {"medium": info["policies"]["medium"], "replay": info["replay"],
                "medium_rule": info["medium_rule"]}
    info["policies"]["medium"] = _save_and_score(cfg, policy_dir, "medium", medium, chosen, log)
    info["replay"] = _save_replay(policy_dir, kept[:medium],
                                  [s["env_steps"] for s in info["snapshots"][:medium + 1]])
    info["reselected"] = {"previous": previous, "device": _device(),
                          "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


# ---------------------------------------------------------------------------------------- CLI
def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m dstacks_jax.datagen.behaviour",
                                description="Train locomotion behaviour policies (brax SAC).")
    p.add_argument("--env", choices=LOCOMOTION_ENV_NAMES)
    p.add_argument("--out", help="policy directory to write")
    p.add_argument("--reselect", metavar="DIR", default=None,
                   help="apply the current medium rule to the policy directory DIR (no "
                        "training; --env / --out not used)")
    p.add_argument("--preset", default="paper", choices=PRESETS)
    p.add_argument("--num_timesteps", type=int, default=None)
    p.add_argument("--snapshot_every", type=int, default=None)
    p.add_argument("--max_seconds", type=float, default=None)
    p.add_argument("--physics", default=None, choices=("cpu", "mjx"))
    p.add_argument("--seed", type=int, default=None)
    args = p.parse_args(argv)
    if args.reselect is None and (args.env is None or args.out is None):
        p.error("--env and --out are required (unless --reselect DIR)")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)

    def log(line: str) -> None:
        print(line, flush=True)

    if args.reselect is not None:
        reselect_medium(args.reselect, log=log)
        return 0
    overrides = {k: v for k, v in (("num_timesteps", args.num_timesteps),
                                   ("snapshot_every", args.snapshot_every),
                                   ("max_seconds", args.max_seconds),
                                   ("physics", args.physics), ("seed", args.seed))
                 if v is not None}
    cfg = preset_config(args.env, args.preset, **overrides)

    log(f"training {cfg.env_name} behaviour policies: {json.dumps(cfg.to_dict())}")
    info = train_behaviour(cfg, args.out, log=log)
    for name in ("medium", "expert"):
        s = info["policies"][name]["scores"]["stochastic"]
        log(f"{name}: {s['mean']:.1f} +- {s['stderr']:.1f} (steps "
            f"{info['policies'][name]['env_steps']:,})")
    log(f"medium-replay: {info['replay']['total_steps']:,} steps over "
        f"{len(info['replay']['segments'])} snapshots")
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["BehaviourTrainConfig", "MEDIUM_RULE", "PRESETS", "Snapshot", "TRAINERS", "main",
           "preset_config", "reselect_medium", "replay_segments", "select_from_records",
           "select_medium_expert", "train_behaviour"]
