"""Several training seeds of one experiment in one program: training and evaluation.

A seed group trains in ONE jitted program (`dstacks_jax.loop.fit_seeds`: the fused step vmapped
over the seeds) and evaluates in ONE batched rollout (`envs.make_sweep_evaluate` over the seeds'
parameters: each seed's policy on its own episodes). Each seed writes its own work directory,
WORKDIR/seed_<s>/, with what a run of that seed alone writes: config.json (its seed recorded),
checkpoints/, metrics.jsonl, tensorboard/, learning_curves.png, eval.json and plots. Seed s takes the keys a
run with `seed = s` takes (init key PRNGKey(s); the evaluation seed of the experiment), so its
results equal that run's within float tolerance.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

from dstacks_jax.configs import ConfigError, ExperimentConfig
from dstacks_jax.experiment.datasets import (adapt_dataset_to_env, load_experiment_episodes,
                                             data_record, prepare_datasets,
                                             write_data_record)
from dstacks_jax.experiment.spec import build_stack_config, parse_experiment
from dstacks_jax.experiment.training import write_resolved_config
from dstacks_jax.loop import fit_seeds
from dstacks_jax.stack import DecisionStack
from dstacks_jax.train import TrainState

SEED_DIR_PREFIX = "seed_"


def check_seeds(seeds: Sequence[int]) -> list[int]:
    """The seeds as a list, after checking they are distinct integers >= 0 (at least one)."""
    seeds = list(seeds)
    if not seeds:
        raise ConfigError("--seeds: give at least one training seed")
    bad = [s for s in seeds if not isinstance(s, int) or isinstance(s, bool) or s < 0]
    if bad:
        raise ConfigError(f"--seeds: training seeds must be integers >= 0, got {bad[0]!r}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds: {seeds} lists a seed twice")
    return seeds


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2] (checked by check_seeds)."""
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ConfigError(f"--seeds: expected comma-separated integers such as 0,1,2, "
                          f"got {text!r}") from None
    return check_seeds(seeds)


def seed_workdirs(workdir: str, seeds: Sequence[int]) -> list[str]:
    """WORKDIR/seed_<s> of every seed."""
    return [os.path.join(workdir, f"{SEED_DIR_PREFIX}{s}") for s in seeds]


def train_experiment_seeds(config: Any, workdir: str, seeds: Sequence[int],
                           on_log: Callable[[int, dict], None] | None = None,
                           progress: Callable[[int, int], None] | None = None, *,
                           show_progress: bool = False
                           ) -> tuple[DecisionStack, TrainState, list[str]]:
    """`train_experiment` of every seed in `seeds` at once (one program; the experiment's own
    `seed` is replaced by each of them). Returns (stack, seed-stacked state, seed workdirs);
    resumes a group whose directories hold checkpoints. on_log(seed, record)."""
    from dstacks_jax.monitoring.curves import save_learning_curves
    from dstacks_jax.monitoring.progress import Progress

    seeds = check_seeds(seeds)
    experiment, stack_fields = parse_experiment(config)
    with Progress(0, "datagen", enabled=show_progress and progress is None) as datagen_bar:
        episodes = load_experiment_episodes(
            experiment.data, progress or (datagen_bar if show_progress else None))
    workdirs = seed_workdirs(workdir, seeds)
    record = data_record(episodes)  # the file is hashed once for the group
    for directory in workdirs:
        write_data_record(directory, record)
    episodes = adapt_dataset_to_env(episodes, experiment)
    stack_config = build_stack_config(stack_fields, episodes)
    train_data, val_data = prepare_datasets(experiment, stack_config, episodes)
    stack = DecisionStack(stack_config, train_data.normalizers)
    for seed, directory in zip(seeds, workdirs):
        write_resolved_config(directory, dataclasses.replace(experiment, seed=seed),
                              stack_config)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    log = None if on_log is None else (lambda index, record: on_log(seeds[index], record))
    state = fit_seeds(stack, experiment.train, train_data, keys, workdirs, seeds=seeds,
                      validation=val_data, on_log=log, progress=show_progress)
    for directory in workdirs:
        save_learning_curves(directory)
    return stack, state, workdirs


def evaluate_stack_seeds(stack: DecisionStack, params: dict, experiment: ExperimentConfig,
                         seeds: Sequence[int], workdirs: Sequence[str] | None = None,
                         step: int | None = None) -> list[dict]:
    """`evaluate_stack` of every seed's parameters in ONE batched rollout.

    params: {role: params} with leaves [S, ...] (`stack_params` of a seed-stacked state), swept
    in one program (`envs.make_sweep_evaluate`). Each seed's episodes take the evaluation keys
    of `experiment.eval.seed`, as its own evaluation would; each seed's eval.json (wall_time_s:
    the shared rollout's) goes to its workdir.
    """
    from dstacks_jax.envs.evaluate import make_sweep_evaluate
    from dstacks_jax.experiment.environment import make_experiment_env
    from dstacks_jax.experiment.evaluation import (check_env_fits, evaluation_report,
                                                   planner_settings, with_resolved_target,
                                                   write_evaluation)

    seeds = check_seeds(seeds)
    if workdirs is not None and len(workdirs) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds but {len(workdirs)} work directories")
    env = make_experiment_env(experiment)
    check_env_fits(env, stack, experiment)
    experiment = with_resolved_target(experiment, stack)
    ecfg = experiment.eval
    target = ecfg.target_return if stack.config.goal_kind == "return" else None
    inputs = stack.planner_inputs(params, target)
    # The parameters carry the seed axis; normalisers, target and controls are shared.
    axes = inputs.replace(params=0, normalizers=None, target_return=None, controls=None)
    run = make_sweep_evaluate(stack.as_param_policy(), env, ecfg.num_episodes, axes,
                              max_steps=ecfg.max_steps or None, backend=ecfg.backend,
                              return_trajectories=True)
    start = time.perf_counter()
    results = run(jax.random.PRNGKey(ecfg.seed), inputs)
    wall = time.perf_counter() - start
    if len(results) != len(seeds):
        raise ValueError(f"params hold {len(results)} seeds, expected {len(seeds)}")
    planner = planner_settings(stack)  # the seeds share one planner
    reports = []
    for index, (seed, result) in enumerate(zip(seeds, results)):
        seed_experiment = dataclasses.replace(experiment, seed=seed)
        report = evaluation_report(seed_experiment, result, step, wall, scored_as=env.name,
                                   planner=planner, target_return=target)
        report["seeds_in_rollout"] = len(seeds)
        if workdirs is not None:
            write_evaluation(workdirs[index], seed_experiment, result, report)
        reports.append(report)
    return reports
