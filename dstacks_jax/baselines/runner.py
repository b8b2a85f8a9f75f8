"""Train and evaluate any registered baseline method on the stack's data pipeline.

A baseline experiment file's `get_config()` returns a ConfigDict with
    seed, method (a METHODS name), method_config (that method's config fields),
    data (DataConfig), train (BaselineTrainConfig), env (EnvConfig), eval (EvalConfig)
and `run_baseline(config, workdir)` then:
  * loads the dataset as the stack does (registry or path), adapts it to the evaluation env
    (POMDP occlusion, action transforms), splits it by episode and fits the normalisers on the
    training split -> `MethodData`;
  * trains with `train_steps` calls, logging to metrics.jsonl and TensorBoard every
    train.log_every steps and writing orbax checkpoints (train state, normaliser arrays, JSON
    meta) every train.checkpoint_every steps; learning_curves.png at the end;
  * evaluates `policy(state)` with the batched `envs.evaluate` on eval.num_episodes seeds and
    writes eval.json and scores.png (Maze2D: rollouts.png).
The work directory has the stack's layout (config.json, metrics.jsonl, tensorboard/,
checkpoints/, eval.json, plots). Running into a directory that holds a run resumes it (the
train key of each call is derived from the step, so a resumed run makes the updates an
uninterrupted one makes); a different configuration there is a ConfigError, except train.steps
(to extend a run), env and eval.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp

import dstacks_jax
from dstacks_jax.baselines.method import (METHODS, MethodData, MethodSpec, OfflineMethod,
                                          get_method)
from dstacks_jax.configs import (ConfigError, DataConfig, EnvConfig, EvalConfig,
                                 ExperimentConfig, from_dict, to_dict)
from dstacks_jax.data.episodes import split_by_episode
from dstacks_jax.data.normalizers import fit_data_normalizers

if TYPE_CHECKING:
    from dstacks_jax.monitoring.progress import Progress

CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
RESOLVED_CONFIG_FILE = "config.json"
EVAL_FILE = "eval.json"
FORMAT_VERSION = 1
MAZE_GOAL_DIMS = (0, 1)  # Maze2D's goal is the target (x, y): observation dims 0 and 1


@dataclasses.dataclass(frozen=True)
class BaselineTrainConfig:
    """steps: optimiser steps in all; log_every / checkpoint_every: multiples of the method's
    steps_per_call, as steps is."""

    steps: int = 1000
    log_every: int = 100
    checkpoint_every: int = 1000


@dataclasses.dataclass(frozen=True)
class BaselineExperiment:
    """The typed sections of a baseline experiment (method_config is typed by the method)."""

    seed: int = 0
    method: str = ""
    data: DataConfig = DataConfig()
    train: BaselineTrainConfig = BaselineTrainConfig()
    env: EnvConfig = EnvConfig()
    eval: EvalConfig = EvalConfig()

    def as_experiment(self) -> ExperimentConfig:
        """The stack's experiment view of the same data / env / eval (for the shared helpers)."""
        return ExperimentConfig(seed=self.seed, data=self.data, env=self.env, eval=self.eval)


def is_baseline_config(config: Any) -> bool:
    """Whether an experiment ConfigDict / mapping describes a baseline run (has `method`)."""
    values = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    return "method" in values


def parse_baseline(config: Any) -> tuple[BaselineExperiment, MethodSpec, Any]:
    """(experiment, method spec, method config) of a baseline ConfigDict or mapping; unknown
    keys, wrong types and unregistered methods raise ConfigError."""
    values = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    method_values = dict(values.pop("method_config", {}) or {})
    experiment = from_dict(BaselineExperiment, values)
    if not experiment.method:
        raise ConfigError("method: set the baseline method name (e.g. 'iql')")
    spec = get_method(experiment.method)
    method_cfg = from_dict(spec.config_type, method_values, "method_config")
    steps_per_call = getattr(method_cfg, "steps_per_call", None)
    if not isinstance(steps_per_call, int) or steps_per_call < 1:
        raise ConfigError(f"method_config.steps_per_call must be an int >= 1, got "
                          f"{steps_per_call!r}")
    train = experiment.train
    for name in ("steps", "log_every", "checkpoint_every"):
        value = getattr(train, name)
        if value < 1 or value % steps_per_call:
            raise ConfigError(f"train.{name}={value} must be a positive multiple of "
                              f"method_config.steps_per_call={steps_per_call}")
    return experiment, spec, method_cfg


def goal_kind_for(env_name: str) -> str:
    """"position" for Maze2D (the goal is a target (x, y)), else "return"."""
    return "position" if env_name.startswith("maze2d") else "return"


def build_method_data(experiment: BaselineExperiment,
                      progress: Callable[[int, int], None] | None = None,
                      workdir: str | None = None) -> MethodData:
    """The stack's data pipeline: load, adapt to the eval env, split, fit the normalisers.
    workdir: where to record (or check) which data file the run uses (data.json)."""
    from dstacks_jax.experiment.datasets import (adapt_dataset_to_env, data_record,
                                                 load_experiment_episodes, write_data_record)
    from dstacks_jax.experiment.environment import env_name_for, make_experiment_env

    stack_view = experiment.as_experiment()
    loaded = load_experiment_episodes(experiment.data, progress)
    if workdir is not None:
        write_data_record(workdir, data_record(loaded))
    episodes = adapt_dataset_to_env(loaded, stack_view)
    data = experiment.data
    train, validation = split_by_episode(episodes, data.val_fraction, data.split_seed)
    env_name = env_name_for(stack_view)
    goal_kind = goal_kind_for(env_name)
    normalizers = fit_data_normalizers(
        train, data.normalizer, reward_scale=data.reward_scale, returns_scale=data.returns_scale,
        goal_obs_dims=MAZE_GOAL_DIMS if goal_kind == "position" else None)
    env = make_experiment_env(stack_view)
    if env.observation_size != train.obs_dim or env.action_size != train.act_dim:
        raise ConfigError(f"env {env_name} has observation/action sizes ({env.observation_size}, "
                          f"{env.action_size}) but the dataset has ({train.obs_dim}, "
                          f"{train.act_dim})")
    return MethodData(train=train, validation=validation, normalizers=normalizers,
                      env_name=data.name or env_name, goal_kind=goal_kind, gamma=data.gamma,
                      returns_scale=data.returns_scale, reward_scale=data.reward_scale,
                      episode_length=int(env.episode_length))


# ---------------------------------------------------------------------------------------------
# Work directory: resolved config, checkpoints


def resolved_config(experiment: BaselineExperiment, method_cfg: Any) -> dict:
    return {**to_dict(experiment), "method_config": to_dict(method_cfg)}


def trained_settings(method: str, method_config: dict) -> dict:
    """`method_config` without the method's evaluation_fields: what a checkpoint's training
    depends on (resumes and evaluations compare this)."""
    spec = METHODS.get(method)
    skip = set(spec.evaluation_fields) if spec is not None else set()
    return {k: v for k, v in method_config.items() if k not in skip}


def write_resolved_config(workdir: str, resolved: dict) -> None:
    """config.json; an existing one must agree except train.steps, env, eval and the method's
    evaluation_fields."""
    os.makedirs(workdir, exist_ok=True)
    path = os.path.join(workdir, RESOLVED_CONFIG_FILE)
    if os.path.exists(path):
        with open(path) as f:
            previous = json.load(f)
        comparable = lambda c: {**c, "train": {**c.get("train", {}), "steps": None},
                                "env": None, "eval": None,
                                "method_config": trained_settings(c.get("method"),
                                                                  c.get("method_config", {}))}
        old, new = comparable(previous), comparable(resolved)
        if old != new:
            changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ConfigError(f"{workdir} holds a run with a different configuration (sections "
                              f"{changed} differ); use another --workdir or --overwrite")
    with open(path, "w") as f:
        json.dump(resolved, f, indent=2, sort_keys=True)


def _manager(directory: str) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                                 item_names=("state", "normalizers", "meta"))


def save_method_checkpoint(directory: str, step: int, state: Any, data: MethodData,
                           resolved: dict) -> None:
    """The train state, the normaliser arrays and a JSON meta (method, its config, step)."""
    from dstacks_jax.checkpoints import _normalizer_items

    arrays, normalizer_meta = _normalizer_items(data.normalizers)
    meta = {"format_version": FORMAT_VERSION, "library_version": dstacks_jax.__version__,
            "step": int(step), "method": resolved["method"],
            "method_config": resolved["method_config"], "normalizers": normalizer_meta}
    manager = _manager(directory)
    manager.save(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardSave(jax.device_get(state)),
        normalizers=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)), force=True)
    manager.wait_until_finished()
    manager.close()


def restore_method_checkpoint(directory: str, method: OfflineMethod, key: jax.Array,
                              resolved: dict) -> tuple[int, Any] | None:
    """(step, state) of the latest checkpoint in `directory`, restored into the structure
    `method.init` builds; None when there is none. A checkpoint of another method or config is
    a CheckpointError."""
    from dstacks_jax.checkpoints import CheckpointError

    if not os.path.isdir(directory):
        return None
    manager = _manager(directory)
    try:
        step = manager.latest_step()
        if step is None:
            return None
        meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"{directory}: baseline checkpoint format "
                                  f"{meta.get('format_version')} is not {FORMAT_VERSION}")
        if meta.get("method") != resolved["method"] or \
                trained_settings(resolved["method"], meta.get("method_config") or {}) != \
                trained_settings(resolved["method"], resolved["method_config"]):
            raise CheckpointError(
                f"{directory} holds a checkpoint of method {meta.get('method')!r} with config "
                f"{meta.get('method_config')}; resuming would mix runs. Use another work "
                f"directory or --overwrite")
        abstract = jax.eval_shape(method.init, key)
        try:
            state = manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))["state"]
        except (ValueError, KeyError) as e:
            raise CheckpointError(f"{directory} step {step}: stored arrays do not match the "
                                  f"{resolved['method']} train state: {e}") from e
        return int(step), state
    finally:
        manager.close()


# ---------------------------------------------------------------------------------------------
# Training


def _metric_key(method_name: str, name: str) -> str:
    """'critic/loss' -> 'train/critic/loss'; 'loss' -> 'train/<method>/loss' (the stack's
    'train/<part>/loss' keys, so learning curves draw one panel per part)."""
    return f"train/{name}" if "/" in name else f"train/{method_name}/{name}"


class RunLog:
    """One work directory's training record: metrics.jsonl (cut back to the step a run resumes
    from), TensorBoard scalars and orbax checkpoints. A single run keeps one; a seed group
    (`baselines.seeds`) one per seed, fed by the same loop (`train_loop`)."""

    def __init__(self, method_name: str, workdir: str, data: MethodData, resolved: dict,
                 step: int, on_log: Callable[[dict], None] | None = None):
        from dstacks_jax.loop import _truncate_jsonl

        self.method_name, self.workdir, self.data, self.resolved = (method_name, workdir, data,
                                                                    resolved)
        self.on_log = on_log
        self.metrics_path = os.path.join(workdir, METRICS_FILE)
        self.checkpoint_dir = os.path.join(workdir, CHECKPOINT_DIR)
        _truncate_jsonl(self.metrics_path, step)
        self.resumed_step = step
        self.writer = None  # opened at the first record: a finished run resumed adds no file

    def log(self, step: int, metrics: dict, steps_per_second: float, elapsed_s: float) -> None:
        """Appends one record of host metrics; a non-finite one is a TrainingError."""
        from dstacks_jax.loop import _append_jsonl, _numeric
        from dstacks_jax.monitoring.tensorboard import SummaryWriter
        from dstacks_jax.train import TrainingError

        values = {_metric_key(self.method_name, k): float(v) for k, v in metrics.items()}
        bad = sorted(k for k, v in values.items() if not np.isfinite(v))
        if bad:
            raise TrainingError(f"{self.method_name}: non-finite {bad} by step {step} "
                                f"({self.workdir})")
        record = {"step": step, "steps_per_second": steps_per_second, "elapsed_s": elapsed_s,
                  **values}
        _append_jsonl(self.metrics_path, record)
        if self.writer is None:
            # hides what an earlier process logged after the checkpoint this run resumed from
            self.writer = SummaryWriter(os.path.join(self.workdir, TENSORBOARD_DIR),
                                        start_step=self.resumed_step + 1)
        self.writer.scalars(_numeric(record), step)
        self.writer.flush()
        if self.on_log is not None:
            self.on_log(record)

    def checkpoint(self, step: int, state: Any) -> None:
        save_method_checkpoint(self.checkpoint_dir, step, state, self.data, self.resolved)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def train_loop(train_steps: Callable, state: Any, keys_at: Callable[[int], jax.Array],
               step: int, cfg: BaselineTrainConfig, steps_per_call: int,
               logs: Sequence[RunLog], run_slice: Callable[[Any, int], Any],
               progress: Progress) -> tuple[int, Any]:
    """Calls train_steps(state, keys_at(step)) until cfg.steps, logging and checkpointing run i
    (logs[i]) from run_slice(tree, i) of the metrics and the state (one run: the tree itself;
    a seed group: its i-th seed). Returns (step, state)."""
    start = last_time = time.perf_counter()
    last_step = step
    while step < cfg.steps:
        state, metrics = train_steps(state, keys_at(step))
        step += steps_per_call
        if step % cfg.log_every == 0 or step >= cfg.steps:
            host = jax.device_get(metrics)
            now = time.perf_counter()
            speed = (step - last_step) / (now - last_time)
            for index, run_log in enumerate(logs):
                run_log.log(step, run_slice(host, index), speed, now - start)
            progress.update(step)
            last_time, last_step = now, step
        if step % cfg.checkpoint_every == 0 or step >= cfg.steps:
            for index, run_log in enumerate(logs):
                run_log.checkpoint(step, run_slice(state, index))
    return step, state


def run_keys(experiment: BaselineExperiment) -> tuple[jax.Array, jax.Array]:
    """(init key, train key) of a run with `experiment.seed`: a run alone and the same seed in a
    seed group derive them here, so the two make the same updates."""
    init_key, train_key = jax.random.split(jax.random.PRNGKey(experiment.seed))
    return init_key, train_key


def train_method(method: OfflineMethod, steps_per_call: int, experiment: BaselineExperiment,
                 data: MethodData, workdir: str, resolved: dict, *,
                 on_log: Callable[[dict], None] | None = None, progress: bool = False
                 ) -> tuple[int, Any]:
    """Trains to train.steps, resuming from the work directory's checkpoint; (step, state)."""
    from dstacks_jax.monitoring.progress import Progress

    init_key, train_key = run_keys(experiment)
    restored = restore_method_checkpoint(os.path.join(workdir, CHECKPOINT_DIR), method,
                                         init_key, resolved)
    step, state = restored if restored is not None else (0, jax.jit(method.init)(init_key))
    run_log = RunLog(experiment.method, workdir, data, resolved, step, on_log)
    bar = Progress(experiment.train.steps, "train", enabled=progress, initial=step)
    try:
        return train_loop(method.train_steps, state,
                          lambda at: jax.random.fold_in(train_key, at), step, experiment.train,
                          steps_per_call, [run_log], lambda tree, _: tree, bar)
    finally:
        bar.close()
        run_log.close()


# ---------------------------------------------------------------------------------------------
# Evaluation


def evaluate_method(method: OfflineMethod, state: Any, experiment: BaselineExperiment,
                    workdir: str | None = None, step: int | None = None) -> dict:
    """Batched closed-loop evaluation of policy(state) on eval.num_episodes seeds; writes
    eval.json and scores.png (Maze2D: rollouts.png) into `workdir` if given."""
    from dstacks_jax.envs.evaluate import make_evaluate
    from dstacks_jax.experiment.environment import make_experiment_env

    env = make_experiment_env(experiment.as_experiment())
    ecfg = experiment.eval
    run = make_evaluate(method.policy(state), env, ecfg.num_episodes,
                        max_steps=ecfg.max_steps or None, backend=ecfg.backend,
                        return_trajectories=True)
    start = time.perf_counter()
    result = run(jax.random.PRNGKey(ecfg.seed))
    report = evaluation_report(method, experiment, result, time.perf_counter() - start, step)
    if workdir is not None:
        write_evaluation(workdir, experiment, result, report)
    return report


def evaluation_report(method: OfflineMethod, experiment: BaselineExperiment, result: Any,
                      wall_time_s: float, step: int | None) -> dict:
    """eval.json's content for one run's EvalResult."""
    from dstacks_jax.experiment.environment import env_name_for
    from dstacks_jax.experiment.evaluation import maze2d_goal_reaching
    from dstacks_jax.report import library_versions

    name = env_name_for(experiment.as_experiment())
    ecfg = experiment.eval
    report = {
        "method": experiment.method, "env": name, "dataset": experiment.data.name,
        "step": step, "num_episodes": ecfg.num_episodes, "eval_seed": ecfg.seed,
        "backend": result.backend, "device": str(jax.devices()[0].device_kind),
        "wall_time_s": wall_time_s, "returns": [float(r) for r in result.returns],
        "lengths": [int(n) for n in result.lengths],
        "scores": [float(s) for s in result.scores],
        "score_mean": result.score_mean, "score_stderr": result.score_stderr,
        "return_mean": float(np.mean(result.returns)),
        "versions": library_versions(),
    }
    report.update(dict(method.derived))
    report.update(maze2d_goal_reaching(name, result))
    return report


def write_evaluation(workdir: str, experiment: BaselineExperiment, result: Any,
                     report: dict) -> None:
    """eval.json, the evaluation's TensorBoard scalars and scores.png (Maze2D: rollouts.png)."""
    from dstacks_jax.envs import plots

    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, EVAL_FILE), "w") as f:
        json.dump(report, f, indent=2)
    if report["step"] is not None:
        _log_evaluation(workdir, report)
    name, ecfg = report["env"], experiment.eval
    label = f"{experiment.method} {experiment.data.name or name}"
    fig = plots.plot_score_bars({label: (report["score_mean"], report["score_stderr"])},
                                title=f"{label}: {ecfg.num_episodes} episodes")
    fig.savefig(os.path.join(workdir, "scores.png"), dpi=100)
    if name.startswith("maze2d") and result.trajectories is not None:
        count = min(ecfg.save_trajectories, ecfg.num_episodes)
        traj = result.trajectories
        fig = plots.plot_rollouts(name, [np.asarray(traj.observations[i, :, :2])
                                         for i in range(count)],
                                  [np.asarray(traj.goals[i]) for i in range(count)],
                                  [f"score {report['scores'][i]:.0f}" for i in range(count)])
        fig.savefig(os.path.join(workdir, "rollouts.png"), dpi=100)


def _log_evaluation(workdir: str, report: dict) -> None:
    """eval/score_mean, eval/score_stderr, eval/return_mean at the training step, in a new
    event file beside the training ones (no SessionLog START: it must hide nothing)."""
    from dstacks_jax.monitoring.tensorboard import SummaryWriter

    with SummaryWriter(os.path.join(workdir, TENSORBOARD_DIR)) as writer:
        writer.scalars({f"eval/{k}": report[k]
                        for k in ("score_mean", "score_stderr", "return_mean")}, report["step"])


# ---------------------------------------------------------------------------------------------
# Entry points


class BaselineRun(NamedTuple):
    """What `prepare_baseline` builds: everything the train and evaluate steps need."""

    experiment: BaselineExperiment
    spec: MethodSpec
    method_cfg: Any
    data: MethodData
    method: OfflineMethod
    resolved: dict


def prepare_baseline(config: Any, workdir: str,
                     progress: Callable[[int, int], None] | None = None) -> BaselineRun:
    """Parses the config, builds the data and the method, writes / checks config.json."""
    experiment, spec, method_cfg = parse_baseline(config)
    resolved = resolved_config(experiment, method_cfg)
    data = build_method_data(experiment, progress, workdir)
    method = spec.make_method(method_cfg, data)
    write_resolved_config(workdir, resolved)
    return BaselineRun(experiment, spec, method_cfg, data, method, resolved)


def run_baseline(config: Any, workdir: str, *, evaluate: bool = True,
                 on_log: Callable[[dict], None] | None = None,
                 show_progress: bool = False) -> dict:
    """Trains (resuming) and evaluates one baseline run; returns {"step", "eval" (or None)}."""
    from dstacks_jax.monitoring.curves import save_learning_curves
    from dstacks_jax.monitoring.progress import Progress

    with Progress(0, "datagen", enabled=show_progress) as datagen_bar:
        run = prepare_baseline(config, workdir, datagen_bar if show_progress else None)
    step, state = train_method(run.method, run.method_cfg.steps_per_call, run.experiment,
                               run.data, workdir, run.resolved, on_log=on_log,
                               progress=show_progress)
    save_learning_curves(workdir)
    report = evaluate_method(run.method, state, run.experiment, workdir, step) if evaluate else None
    return {"step": step, "eval": report}


def evaluate_baseline_workdir(config: Any, workdir: str) -> dict:
    """Evaluates the latest checkpoint of a baseline run in `workdir` (eval.json etc.)."""
    from dstacks_jax.checkpoints import CheckpointError

    run = prepare_baseline(config, workdir)
    init_key, _ = run_keys(run.experiment)
    restored = restore_method_checkpoint(os.path.join(workdir, CHECKPOINT_DIR), run.method,
                                         init_key, run.resolved)
    if restored is None:
        raise CheckpointError(f"no checkpoint found in {os.path.join(workdir, CHECKPOINT_DIR)}")
    step, state = restored
    return evaluate_method(run.method, state, run.experiment, workdir, step)
