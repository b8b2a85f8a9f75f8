"""Training an experiment into a work directory (resumable; config.json records the run)."""

from __future__ import annotations

import json
import os
from typing import Any, Callable

import jax

from dstacks_jax.configs import ConfigError, ExperimentConfig, StackConfig, to_dict
from dstacks_jax.experiment.datasets import (adapt_dataset_to_env, load_experiment_episodes,
                                             data_record, prepare_datasets,
                                             write_data_record)
from dstacks_jax.experiment.spec import build_stack_config, parse_experiment
from dstacks_jax.loop import fit
from dstacks_jax.stack import DecisionStack
from dstacks_jax.train import TrainState

RESOLVED_CONFIG_FILE = "config.json"


def train_experiment(config: Any, workdir: str, on_log: Callable[[dict], None] | None = None,
                     progress: Callable[[int, int], None] | None = None, *,
                     show_progress: bool = False) -> tuple[DecisionStack, TrainState]:
    """Loads / generates data, fits normalisers, trains the three modules; resumes in `workdir`.

    progress: callback (steps_done, total_steps) of dataset generation, if any happens.
    show_progress: progress bars on stderr for data generation (unless `progress` is given) and
    training. Writes <workdir>/learning_curves.png after training (from metrics.jsonl).
    """
    from dstacks_jax.monitoring.curves import save_learning_curves
    from dstacks_jax.monitoring.progress import Progress

    experiment, stack_fields = parse_experiment(config)
    with Progress(0, "datagen", enabled=show_progress and progress is None) as datagen_bar:
        episodes = load_experiment_episodes(
            experiment.data, progress or (datagen_bar if show_progress else None))
    write_data_record(workdir, data_record(episodes))
    episodes = adapt_dataset_to_env(episodes, experiment)
    stack_config = build_stack_config(stack_fields, episodes)
    train_data, val_data = prepare_datasets(experiment, stack_config, episodes)
    stack = DecisionStack(stack_config, train_data.normalizers)
    write_resolved_config(workdir, experiment, stack_config)
    state = fit(stack, experiment.train, train_data, jax.random.PRNGKey(experiment.seed), workdir,
                validation=val_data, on_log=on_log, progress=show_progress)
    save_learning_curves(workdir)
    return stack, state


def write_resolved_config(workdir: str, experiment: ExperimentConfig,
                          stack_config: StackConfig) -> None:
    """config.json: the experiment and the stack as resolved for `workdir`'s runs; refuses a
    work dir whose config.json describes another run (resuming may only extend train.steps or
    change the evaluation)."""
    os.makedirs(workdir, exist_ok=True)
    resolved = {**to_dict(experiment), "stack": to_dict(stack_config)}
    path = os.path.join(workdir, RESOLVED_CONFIG_FILE)
    if os.path.exists(path):
        with open(path) as f:
            previous = json.load(f)
        # Resuming may extend training (train.steps) or evaluate differently (env, eval);
        # anything else would mix two runs.
        comparable = lambda c: {**c, "train": {**c["train"], "steps": None}, "env": None,
                                "eval": None}
        if comparable(previous) != comparable(resolved):
            changed = sorted(k for k in resolved if comparable(previous).get(k) !=
                             comparable(resolved)[k])
            raise ConfigError(
                f"{workdir} holds a run with a different configuration (sections {changed} "
                f"differ); use another --workdir or --overwrite")
    with open(path, "w") as f:
        json.dump(resolved, f, indent=2, sort_keys=True)
