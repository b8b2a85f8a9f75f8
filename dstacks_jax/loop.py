"""The outer training loop: jitted fused steps, metrics to JSONL and TensorBoard, orbax checkpoints,
exact resume.

On resume, metrics.jsonl drops the records after the checkpoint step (they are redone), and the
TensorBoard writer opens a NEW event file that starts with a SessionLog START at the first step
it will log: TensorBoard then hides the events of earlier files from that step on (steps a
crashed run logged but never checkpointed), so each step shows the value of the run that kept it.
"""

from __future__ import annotations

import json
import os
import time
from typing import Callable

import jax
import numpy as np

from dstacks_jax.checkpoints import latest_step, load_checkpoint, save_checkpoint
from dstacks_jax.configs import TrainConfig, to_dict, validate_train
from dstacks_jax.data.windows import WindowedDataset
from dstacks_jax.monitoring.progress import Progress
from dstacks_jax.monitoring.tensorboard import SummaryWriter
from dstacks_jax.stack import DecisionStack
from dstacks_jax.train import (TrainingError, TrainState, check_finite, data_mesh,
                               init_train_state, make_module_parallel_step, make_train_step)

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
