"""The outer training loop: jitted fused steps, metrics to JSONL and TensorBoard, orbax checkpoints,
exact resume.

On resume, metrics.jsonl drops the records after the checkpoint step (they are redone), and the
TensorBoard writer opens a NEW event file that starts with a SessionLog START at the first step
it will log: TensorBoard then hides the events of earlier files from that step on (steps a
crashed run logged but never checkpointed), so each step shows the value of the run that kept it.

`fit_seeds` trains several seeds in one program and writes each seed's work directory as `fit`
writes one.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from typing import Callable, Sequence

import jax
import numpy as np

from dstacks_jax.checkpoints import (delete_steps_after, latest_step, load_checkpoint,
                                    save_checkpoint)
from dstacks_jax.configs import ConfigError, TrainConfig, to_dict, validate_train
from dstacks_jax.data.windows import WindowedDataset
from dstacks_jax.monitoring.progress import Progress
from dstacks_jax.monitoring.tensorboard import SummaryWriter
from dstacks_jax.stack import DecisionStack
from dstacks_jax.train import (TrainingError, TrainState, check_finite, check_finite_seeds,
                               data_mesh, init_seed_states, init_train_state,
                               make_module_parallel_step, make_train_step, seed_state,
                               stack_seed_states)

CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def fit(stack: DecisionStack, cfg: TrainConfig, dataset: WindowedDataset, key: jax.Array,
        workdir: str, *, validation: WindowedDataset | None = None,
        on_log: Callable[[dict], None] | None = None, progress: bool = False) -> TrainState:
    """Trains all modules for `cfg.steps` steps, resuming from `workdir` if it holds a checkpoint.

    Resuming restores params, EMA, optimizer states, step and RNG, so an interrupted run continues
    with exactly the updates an uninterrupted one makes. Every `cfg.log_every` steps a record
    goes to <workdir>/metrics.jsonl and its numbers to TensorBoard (<workdir>/tensorboard, same
    tags as the JSON keys). progress: a bar on stderr, updated at those logging steps only (the
    loop syncs with the device there anyway).
    """
    validate_train(cfg)
    os.makedirs(workdir, exist_ok=True)
    checkpoint_dir = os.path.join(workdir, CHECKPOINT_DIR)
    state = _initial_state(stack, cfg, key, checkpoint_dir)
    metrics_path = os.path.join(workdir, METRICS_FILE)
    _truncate_jsonl(metrics_path, int(state.step))
    step_fn, state, data = _step_function(stack, cfg, state, dataset)
    validation_fn = _validation_function(stack, cfg, validation)
    start_time = last_time = time.perf_counter()
    resume_step = last_step = int(state.step)
    bar = Progress(cfg.steps, "train", enabled=progress, initial=resume_step)
    writer = None  # opened at the first record: a finished run resumed writes no empty file
    try:
        while int(state.step) < cfg.steps:
            state, metrics = step_fn(state, data)
            step = int(state.step)
            if step % cfg.log_every == 0 or step >= cfg.steps:
                check_finite(state, metrics)
                now = time.perf_counter()
                record = {"step": step, "steps_per_second": (step - last_step) / (now - last_time),
                          "elapsed_s": now - start_time,  # wall time of this fit call so far
                          **_flatten(jax.device_get(metrics))}
                if validation_fn is not None:
                    record.update(validation_fn(state, step))
                _append_jsonl(metrics_path, record)
                if writer is None:
                    writer = SummaryWriter(os.path.join(workdir, TENSORBOARD_DIR),
                                           start_step=resume_step + 1)
                writer.scalars(_numeric(record), step)
                writer.flush()
                bar.update(step, **_loss_postfix(record))
                if on_log is not None:
                    on_log(record)
                last_time, last_step = now, step
            if step % cfg.checkpoint_every == 0 or step >= cfg.steps:
                check_finite(state, metrics)
                save_checkpoint(checkpoint_dir, state, stack, cfg)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    return state


def _numeric(record: dict) -> dict:
    """The TensorBoard scalars of a metrics record: every number but the step."""
    return {k: v for k, v in record.items()
            if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool)}


def _loss_postfix(record: dict) -> dict:
    """{"observation": loss, "reward": ..., "action": ...}: what the progress bar shows."""
    losses = {k.split("/")[1]: v for k, v in record.items()
              if k.startswith("train/") and k.endswith("/loss")}
    order = {"observation": 0, "reward": 1, "action": 2}
    return dict(sorted(losses.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))


def _initial_state(stack, cfg, key, checkpoint_dir) -> TrainState:
    if latest_step(checkpoint_dir) is None:
        return init_train_state(stack, cfg, key)
    saved_stack, state, saved_cfg, _ = load_checkpoint(checkpoint_dir)
    if to_dict(saved_stack.config) != to_dict(stack.config):
        raise TrainingError(
            f"{checkpoint_dir} holds a different stack configuration; resuming would mix runs. "
            f"Use another work directory or --overwrite.")
    return state


def _step_function(stack, cfg, state, dataset):
    devices = jax.devices()
    if cfg.parallelism == "modules" and len(devices) > 1:
        place, step = make_module_parallel_step(stack, cfg, devices)
        state, datasets = place(state, dataset)
        return step, state, datasets
    mesh = data_mesh(devices) if len(devices) > 1 else None
    return make_train_step(stack, cfg, mesh), state, dataset


def _validation_function(stack, cfg, validation):
    """Teacher-forced validation loss of every module on a fixed set of windows (EMA params)."""
    if validation is None:
        return None
    from dstacks_jax.data.windows import sample_batch
    from dstacks_jax.train import window_from_batch

    @jax.jit
    def evaluate(params, key):
        batch = sample_batch(validation, key, cfg.batch_size)
        window = window_from_batch(batch, stack.config.goal_kind)
        window = window.truncate(stack.config.window_length)
        return {role: loss for role, (loss, _) in stack.losses(params, window, key).items()}

    def run(state: TrainState, step: int) -> dict:
        params = {r: m.ema_params for r, m in state.modules.items()}
        losses = [jax.device_get(evaluate(params, jax.random.PRNGKey(i))) for i in range(4)]
        return {f"val/{role}": float(np.mean([l[role] for l in losses])) for role in losses[0]}

    return run


def _flatten(metrics: dict, prefix: str = "train") -> dict:
    flat = {}
    for role, values in metrics.items():
        for name, value in values.items():
            flat[f"{prefix}/{role}/{name}"] = float(value)
    return flat


def _append_jsonl(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_jsonl(path: str, last_step: int) -> None:
    """Drops records logged after the checkpoint a run resumes from (they will be redone)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        records = [line for line in f if line.strip() and json.loads(line)["step"] <= last_step]
    with open(path, "w") as f:
        f.writelines(records)


# ---------------------------------------------------------------------------------------------
# Several training seeds in one program


def fit_seeds(stack: DecisionStack, cfg: TrainConfig, dataset: WindowedDataset, keys: jax.Array,
              workdirs: Sequence[str], *, seeds: Sequence[int] | None = None,
              validation: WindowedDataset | None = None,
              on_log: Callable[[int, dict], None] | None = None,
              progress: bool = False) -> TrainState:
    """`fit` of S seeds at once: one jitted step vmapped over the seeds (train.py).

    keys: [S] init keys (seed s's run alone would take keys[s]); workdirs: S directories, each
    written as `fit` writes its own (checkpoints/, metrics.jsonl, tensorboard/). Resuming needs
    every directory of the group at a common checkpoint step (seeds are saved one after another,
    so after an interruption between them the group resumes from the last step all of them
    hold; stopped between its seeds' first saves, it starts again from step 0). seeds: labels
    of the seeds in messages (default 0..S-1). on_log(index, record) gets each seed's record.
    Returns the seed-stacked TrainState (leaves [S, ...]).
    """
    validate_train(cfg)
    workdirs = list(workdirs)
    if len(workdirs) != len(keys) or len(set(map(os.path.abspath, workdirs))) != len(workdirs):
        raise ValueError(f"need one distinct work directory per key: {len(keys)} keys, "
                         f"workdirs {workdirs}")
    seeds = list(range(len(workdirs))) if seeds is None else list(seeds)
    if len(jax.devices()) > 1 or cfg.parallelism != "data":
        # Checked again by make_train_step; here before any file is written.
        raise ConfigError(
            f"training several seeds in one program runs on one device with "
            f"train.parallelism='data' (got {len(jax.devices())} devices, parallelism="
            f"{cfg.parallelism!r}); train the seeds in separate runs, or make one device visible")
    checkpoint_dirs = [os.path.join(w, CHECKPOINT_DIR) for w in workdirs]
    for w in workdirs:
        os.makedirs(w, exist_ok=True)
    state = _initial_seed_states(stack, cfg, keys, checkpoint_dirs)
    resume_step = last_step = int(state.step[0])
    metrics_paths = [os.path.join(w, METRICS_FILE) for w in workdirs]
    for path in metrics_paths:
        _truncate_jsonl(path, resume_step)
    step_fn = make_train_step(stack, cfg, None, over_seeds=True)
    validation_fn = _validation_function(stack, cfg, validation)
    start_time = last_time = time.perf_counter()
    bar = Progress(cfg.steps, f"train {len(seeds)} seeds", enabled=progress, initial=resume_step)
    writers = [None] * len(workdirs)
    try:
        while int(state.step[0]) < cfg.steps:
            state, metrics = step_fn(state, dataset)
            step = int(state.step[0])
            if step % cfg.log_every == 0 or step >= cfg.steps:
                check_finite_seeds(state, seeds)
                now = time.perf_counter()
                metrics = jax.device_get(metrics)
                for index, workdir in enumerate(workdirs):
                    record = {"step": step,
                              # of the whole group: each seed advanced this many steps
                              "steps_per_second": (step - last_step) / (now - last_time),
                              "elapsed_s": now - start_time,
                              **_flatten(jax.tree_util.tree_map(lambda m: m[index], metrics))}
                    if validation_fn is not None:
                        record.update(validation_fn(seed_state(state, index), step))
                    _append_jsonl(metrics_paths[index], record)
                    if writers[index] is None:
                        writers[index] = SummaryWriter(os.path.join(workdir, TENSORBOARD_DIR),
                                                       start_step=resume_step + 1)
                    writers[index].scalars(_numeric(record), step)
                    writers[index].flush()
                    if on_log is not None:
                        on_log(index, record)
                    if index == 0:
                        bar.update(step, **_loss_postfix(record))
                last_time, last_step = now, step
            if step % cfg.checkpoint_every == 0 or step >= cfg.steps:
                check_finite_seeds(state, seeds)
                for index, directory in enumerate(checkpoint_dirs):
                    save_checkpoint(directory, seed_state(state, index), stack, cfg)
    finally:
        bar.close()
        for writer in writers:
            if writer is not None:
                writer.close()
    return state


def _initial_seed_states(stack, cfg, keys, checkpoint_dirs) -> TrainState:
    """Fresh seed-stacked states, or the group's checkpoints at their last common step."""
    steps = [latest_step(d) for d in checkpoint_dirs]
    if all(s is None for s in steps):
        return init_seed_states(stack, cfg, keys)
    missing = [d for d, s in zip(checkpoint_dirs, steps) if s is None]
    saved = [(d, s) for d, s in zip(checkpoint_dirs, steps) if s is not None]
    if missing:
        if not _interrupted_first_save(stack, cfg, saved):
            raise TrainingError(
                f"{missing[0]} holds no checkpoint while other seeds of the group do; resume "
                f"the seeds that trained together as one group, or start the others in another "
                f"run")
        # The group stopped while saving its first checkpoints: the step every seed reached
        # is 0, so the group starts again, as it redoes the steps after a later common step.
        for directory, _ in saved:
            delete_steps_after(directory, 0)
        warnings.warn(f"{len(missing)} of {len(steps)} seeds stopped before their first "
                      f"checkpoint (step {cfg.checkpoint_every}); the group trains again from "
                      f"step 0", stacklevel=3)
        return init_seed_states(stack, cfg, keys)
    common = min(steps)
    states = []
    for directory in checkpoint_dirs:
        if not os.path.isdir(os.path.join(directory, str(common))):  # orbax's step folders
            raise TrainingError(f"{directory} has no checkpoint at step {common}, the last step "
                                f"every seed of the group reached; resume the seeds separately")
        states.append(_load_same_run(directory, common, stack))
    for directory in checkpoint_dirs:
        delete_steps_after(directory, common)  # the group redoes them
    return stack_seed_states(states)


def _load_same_run(directory: str, step: int, stack) -> TrainState:
    """The TrainState saved in `directory` at `step`, refused if another stack saved it."""
    saved_stack, state, _, _ = load_checkpoint(directory, step)
    if to_dict(saved_stack.config) != to_dict(stack.config):
        raise TrainingError(
            f"{directory} holds a different stack configuration; resuming would mix runs. "
            f"Use another work directory or --overwrite.")
    return state


def _interrupted_first_save(stack, cfg, saved: Sequence[tuple[str, int]]) -> bool:
    """Whether the seeds that hold checkpoints hold only the group's first intermediate one
    (step checkpoint_every < steps) of this stack: a group stopped between its seeds' first
    saves. A seed holding a later step, or a final one, trained in another run, so it is kept."""
    if cfg.checkpoint_every >= cfg.steps or any(s != cfg.checkpoint_every for _, s in saved):
        return False
    for directory, step in saved:
        _load_same_run(directory, step, stack)  # raises for another run's checkpoints
    return True
