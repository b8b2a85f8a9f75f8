"""Several training seeds of one baseline in one program: training and evaluation.

The seeds' train states are stacked on a leading axis and trained by the method's
`train_steps` vmapped over it (ONE jitted program for the group), then evaluated in ONE batched
rollout (`envs.make_sweep_evaluate`, the stacked train state being the swept argument: each
seed's policy on its own episodes). This works for every registered method because the data
pipeline does not depend on the training seed (the validation split has its own
`data.split_seed`): the seeds share one `MethodData` and one method, and differ only in their
keys and so in their states.

Each seed writes WORKDIR/seed_<s>/ with what a run of that seed alone writes (config.json with
its seed, data.json, checkpoints/, metrics.jsonl, tensorboard/, learning_curves.png, eval.json
and plots), and takes the keys such a run takes (PRNGKey(s) split into its init and train keys;
the experiment's evaluation seed), so its results equal that run's within float tolerance over
a few steps; the vmapped matrix products round differently, and over thousands of steps the
difference grows (as between two GPU runs of one program). A group resumes when every seed's
directory holds a checkpoint of the same step.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from dstacks_jax.baselines.method import MethodData, OfflineMethod
from dstacks_jax.baselines.runner import (CHECKPOINT_DIR, BaselineExperiment, RunLog,
                                          build_method_data, evaluation_report, parse_baseline,
                                          resolved_config, restore_method_checkpoint,
                                          run_keys, train_loop, write_evaluation,
                                          write_resolved_config)
from dstacks_jax.checkpoints import CheckpointError
from dstacks_jax.configs import ConfigError
from dstacks_jax.envs.evaluate import ParamPolicy
from dstacks_jax.experiment.datasets import DATA_RECORD_FILE, write_data_record
from dstacks_jax.experiment.seeds import check_seeds, seed_workdirs
from dstacks_jax.train import seed_state, stack_seed_states


class BaselineSeeds(NamedTuple):
    """What `prepare_baseline_seeds` builds for a seed group."""

    experiments: list[BaselineExperiment]  # one per seed: the experiment with that seed
    method_cfg: Any
    data: MethodData
    method: OfflineMethod
    resolved: list[dict]  # each seed's config.json
    workdirs: list[str]


def prepare_baseline_seeds(config: Any, workdir: str, seeds: Sequence[int],
                           progress: Callable[[int, int], None] | None = None) -> BaselineSeeds:
    """Parses the config, builds the data and the method once, and writes (or checks) every
    seed's config.json and data.json."""
    seeds = check_seeds(seeds)
    experiment, spec, method_cfg = parse_baseline(config)
    workdirs = seed_workdirs(workdir, seeds)
    data = build_method_data(experiment, progress, workdirs[0])
    with open(os.path.join(workdirs[0], DATA_RECORD_FILE)) as f:
        record = json.load(f)  # the file is hashed once for the group
    for directory in workdirs[1:]:
        write_data_record(directory, record)
    method = spec.make_method(method_cfg, data)
    experiments = [dataclasses.replace(experiment, seed=s) for s in seeds]
    resolved = [resolved_config(e, method_cfg) for e in experiments]
    for directory, config_json in zip(workdirs, resolved):
        write_resolved_config(directory, config_json)
    return BaselineSeeds(experiments, method_cfg, data, method, resolved, workdirs)


def _restore_group(group: BaselineSeeds) -> list[tuple[int, Any] | None]:
    return [restore_method_checkpoint(os.path.join(d, CHECKPOINT_DIR), group.method,
                                      run_keys(e)[0], r)
            for d, e, r in zip(group.workdirs, group.experiments, group.resolved)]


def _group_step(group: BaselineSeeds, restored: Sequence[tuple[int, Any] | None]) -> int:
    """The step every seed's checkpoint holds (0: none has one); seeds at different steps are a
    ConfigError (train them alone to one step, or start the group afresh)."""
    steps = {d: (0 if r is None else r[0]) for d, r in zip(group.workdirs, restored)}
    if len(set(steps.values())) > 1:
        raise ConfigError(f"--seeds: the seeds' work directories hold checkpoints of different "
                          f"steps {steps}; a group trains in lock step. Resume each seed alone "
                          f"(--config.seed=S --workdir DIR/seed_S) or use a new --workdir")
    return next(iter(steps.values()))


def train_baseline_seeds(group: BaselineSeeds, *, on_log: Callable[[int, dict], None] | None = None,
                         progress: bool = False) -> tuple[int, Any]:
    """Trains the group to train.steps in one vmapped program, resuming from the seeds'
    checkpoints; returns (step, seed-stacked state). on_log(seed, record)."""
    from dstacks_jax.monitoring.progress import Progress

    restored = _restore_group(group)
    step = _group_step(group, restored)
    if step == 0:
        init = jax.jit(group.method.init)
        state = stack_seed_states([init(run_keys(e)[0]) for e in group.experiments])
    else:
        state = stack_seed_states([r[1] for r in restored])
    train_keys = jnp.stack([run_keys(e)[1] for e in group.experiments])
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))
    seeds = [e.seed for e in group.experiments]
    logs = [RunLog(e.method, d, group.data, r, step,
                   None if on_log is None else (lambda record, s=s: on_log(s, record)))
            for e, d, r, s in zip(group.experiments, group.workdirs, group.resolved, seeds)]
    first = group.experiments[0]
    bar = Progress(first.train.steps, f"train {len(seeds)} seeds", enabled=progress,
                   initial=step)
    try:
        return train_loop(jax.jit(jax.vmap(group.method.train_steps)), state,
                          lambda at: fold(train_keys, at), step, first.train,
                          group.method_cfg.steps_per_call, logs, seed_state, bar)
    finally:
        bar.close()
        for run_log in logs:
            run_log.close()


def swept_policy(method: OfflineMethod) -> ParamPolicy:
    """The method's policy with its train state as the rollout's argument (so one program
    evaluates a batch of states)."""

    def init(state, observation, goal, key):
        return method.policy(state).init(observation, goal, key)

    def act(state, policy_state, observation, goal, key, previous_reward):
        return method.policy(state).act(policy_state, observation, goal, key, previous_reward)

    return ParamPolicy(init=init, act=act)


def evaluate_baseline_seeds(group: BaselineSeeds, state: Any, step: int | None) -> list[dict]:
    """Every seed's policy (state: seed-stacked) in ONE batched rollout; writes each seed's
    eval.json and plots; returns the reports in seed order."""
    from dstacks_jax.envs.evaluate import make_sweep_evaluate
    from dstacks_jax.experiment.environment import make_experiment_env

    first = group.experiments[0]
    ecfg = first.eval
    env = make_experiment_env(first.as_experiment())
    run = make_sweep_evaluate(swept_policy(group.method), env, ecfg.num_episodes, 0,
                              max_steps=ecfg.max_steps or None, backend=ecfg.backend,
                              return_trajectories=True)
    start = time.perf_counter()
    results = run(jax.random.PRNGKey(ecfg.seed), state)
    wall = time.perf_counter() - start
    if len(results) != len(group.experiments):
        raise ValueError(f"the state holds {len(results)} seeds, expected "
                         f"{len(group.experiments)}")
    reports = []
    for experiment, directory, result in zip(group.experiments, group.workdirs, results):
        report = evaluation_report(group.method, experiment, result, wall, step)
        report["seeds_in_rollout"] = len(group.experiments)
        write_evaluation(directory, experiment, result, report)
        reports.append(report)
    return reports


def run_baseline_seeds(config: Any, workdir: str, seeds: Sequence[int], *,
                       train: bool = True, evaluate: bool = True,
                       on_log: Callable[[int, dict], None] | None = None,
                       show_progress: bool = False) -> dict:
    """Trains (resuming) and / or evaluates a baseline's seed group in WORKDIR/seed_<s>/;
    returns {"step", "workdirs", "evals" (a report per seed, or None)}. Evaluating without
    training needs every seed's checkpoint (CheckpointError otherwise)."""
    from dstacks_jax.monitoring.curves import save_learning_curves
    from dstacks_jax.monitoring.progress import Progress

    with Progress(0, "datagen", enabled=show_progress) as datagen_bar:
        group = prepare_baseline_seeds(config, workdir, seeds,
                                       datagen_bar if show_progress else None)
    if train:
        step, state = train_baseline_seeds(group, on_log=on_log, progress=show_progress)
        for directory in group.workdirs:
            save_learning_curves(directory)
    else:
        restored = _restore_group(group)
        missing = [d for d, r in zip(group.workdirs, restored) if r is None]
        if missing:
            raise CheckpointError(f"no checkpoint found in "
                                  f"{[os.path.join(d, CHECKPOINT_DIR) for d in missing]}")
        step = _group_step(group, restored)
        state = stack_seed_states([r[1] for r in restored])
    evals = evaluate_baseline_seeds(group, state, step) if evaluate else None
    return {"step": step, "workdirs": group.workdirs, "evals": evals}
