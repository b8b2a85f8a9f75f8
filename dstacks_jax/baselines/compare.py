"""Stack vs behaviour cloning vs random on the same data, seeds and training time.

    report = compare_baselines(config, workdir)    # workdir holds a finished `dstacks run`
    python -m dstacks_jax.baselines.compare WORKDIR [--train-seconds S]

Reads the stack's result from `workdir/eval.json` and its training wall time (see
`dstacks_jax.report.train_seconds`), trains BC on the training split of the same dataset with
the stack's normalisers (from its checkpoint) for that wall time, evaluates BC and a uniform
random policy with the same evaluation seed and episode count, and writes `baselines.json` and
`baselines.png` (bar chart: stack / BC / random) into `workdir`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import jax
import numpy as np

from dstacks_jax.baselines.bc import BCConfig, bc_policy, make_bc_data, random_policy, train_bc
from dstacks_jax.configs import ConfigError
from dstacks_jax.report import train_seconds as recorded_train_seconds

BASELINES_FILE = "baselines.json"
BASELINES_PLOT = "baselines.png"
def _summary(result, extra: dict | None = None) -> dict:
    return {"score_mean": result.score_mean, "score_stderr": result.score_stderr,
            "scores": [float(s) for s in result.scores],
            "return_mean": float(np.mean(result.returns)), **(extra or {})}


def _check_same_run(config: Any, workdir: str) -> None:
    """The data / env / eval sections of `config` must match the run's resolved config.json."""
    path = os.path.join(workdir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{workdir} has no config.json; is it a dstacks work directory?")
    with open(path) as f:
        resolved = json.load(f)
    values = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    from dstacks_jax.configs import DataConfig, EnvConfig, EvalConfig, from_dict, to_dict
    for section, cls in (("data", DataConfig), ("env", EnvConfig), ("eval", EvalConfig)):
        given = to_dict(from_dict(cls, dict(values.get(section, {})), section))
        if given != resolved.get(section):
            raise ConfigError(f"config section {section!r} differs from {path}: given {given}, "
                              f"the run used {resolved.get(section)}")


def compare_baselines(config: Any, workdir: str, *, train_seconds: float | None = None,
                      bc_config: BCConfig = BCConfig(), goal_source: str | None = None) -> dict:
    """Trains / evaluates BC and random against the trained stack in `workdir`; returns the report
    also written to `workdir/baselines.json` (and `baselines.png`).

    config: the experiment ConfigDict (or mapping) the run used.
    train_seconds: BC's wall-clock budget; default the stack's (`dstacks_jax.report.train_seconds`).
    goal_source: BC's goal ("dataset" | "hindsight" | "none"); default the dataset's goals when
      it has them and the stack is goal-conditioned, else "hindsight" / "none".
    """
    from dstacks_jax import envs
    from dstacks_jax.checkpoints import load_checkpoint
    from dstacks_jax.data.episodes import split_by_episode
    from dstacks_jax.envs import plots
    from dstacks_jax.experiment.datasets import (DATA_RECORD_FILE, adapt_dataset_to_env,
                                                 data_record, load_experiment_episodes,
                                                 write_data_record)
    from dstacks_jax.experiment.environment import make_experiment_env
    from dstacks_jax.experiment.spec import parse_experiment

    experiment, _ = parse_experiment(config)
    _check_same_run(config, workdir)
    eval_path = os.path.join(workdir, "eval.json")
    if not os.path.exists(eval_path):
        raise FileNotFoundError(f"{eval_path} not found: run `dstacks run` (or evaluate) first")
    with open(eval_path) as f:
        stack_report = json.load(f)
    if train_seconds is None:
        train_seconds, time_source = recorded_train_seconds(workdir)
    else:
        time_source = "argument"

    stack, _, _, _ = load_checkpoint(os.path.join(workdir, "checkpoints"))
    normalizers, stack_cfg = stack.normalizers, stack.config
    # The same view of the data the stack trained on (POMDP occlusion, transformed actions).
    loaded = load_experiment_episodes(experiment.data)
    if os.path.exists(os.path.join(workdir, DATA_RECORD_FILE)):
        # BC must train on the file the stack trained on.
        write_data_record(workdir, data_record(loaded))
    episodes = adapt_dataset_to_env(loaded, experiment)
    train_episodes, _ = split_by_episode(episodes, experiment.data.val_fraction,
                                         experiment.data.split_seed)
    if goal_source is None:
        if stack_cfg.goal_kind == "return":
            goal_source = "none"
        else:
            goal_source = "dataset" if train_episodes.goals is not None else "hindsight"
    data = make_bc_data(train_episodes, normalizers, goal_source, stack_cfg.goal_obs_dims or None)
    bc = train_bc(data, bc_config, jax.random.PRNGKey(experiment.seed), seconds=train_seconds)

    env = make_experiment_env(experiment)
    ecfg = experiment.eval
    policies = {
        "bc": bc_policy(bc.params, bc_config, normalizers, goal_source,
                        stack_cfg.goal_obs_dims or None),
        "random": random_policy(env.action_size),
    }
    results, eval_times = {}, {}
    for name, policy in policies.items():
        start = time.perf_counter()
        results[name] = envs.evaluate(policy, env, ecfg.num_episodes,
                                      jax.random.PRNGKey(ecfg.seed),
                                      max_steps=ecfg.max_steps or None, backend=ecfg.backend)
        eval_times[name] = time.perf_counter() - start

    report = {
        "env": stack_report.get("env"), "num_episodes": ecfg.num_episodes,
        "eval_seed": ecfg.seed, "stack_train_wall_time_s": train_seconds,
        "stack_train_wall_time_source": time_source,
        "stack": {"score_mean": stack_report["score_mean"],
                  "score_stderr": stack_report["score_stderr"],
                  "scores": stack_report["scores"], "step": stack_report.get("step"),
                  "eval_wall_time_s": stack_report.get("wall_time_s")},
        "bc": _summary(results["bc"], {
            "goal_source": goal_source, "train_steps": bc.steps,
            "train_wall_time_s": bc.wall_time_s,
            "final_loss": float(bc.losses[-1]) if len(bc.losses) else None,
            "config": {"hidden_sizes": list(bc_config.hidden_sizes),
                       "activation": bc_config.activation,
                       "learning_rate": bc_config.learning_rate,
                       "batch_size": bc_config.batch_size},
            "eval_wall_time_s": eval_times["bc"]}),
        "random": _summary(results["random"], {"eval_wall_time_s": eval_times["random"]}),
        "load_average": list(os.getloadavg()),
    }
    with open(os.path.join(workdir, BASELINES_FILE), "w") as f:
        json.dump(report, f, indent=2)
    label = experiment.data.name or report["env"]
    bars = {name: (report[name]["score_mean"], report[name]["score_stderr"])
            for name in ("stack", "bc", "random")}
    fig = plots.plot_score_bars(bars, title=f"{label}: {ecfg.num_episodes} episodes")
    fig.savefig(os.path.join(workdir, BASELINES_PLOT), dpi=100)
    return report


def config_from_workdir(workdir: str) -> dict:
    """The experiment mapping of a run, from its resolved config.json (derived sizes dropped)."""
    path = os.path.join(workdir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found")
    with open(path) as f:
        values = json.load(f)
    for name in ("obs_dim", "act_dim", "goal_dim"):
        values["stack"].pop(name, None)
    return values


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", help="work directory of a finished `dstacks run`")
    parser.add_argument("--train-seconds", type=float, default=None,
                        help="BC's training budget (default: the stack's recorded train time)")
    parser.add_argument("--goal-source", default=None, choices=("dataset", "hindsight", "none"))
    args = parser.parse_args(argv)
    try:
        report = compare_baselines(config_from_workdir(args.workdir), args.workdir,
                                   train_seconds=args.train_seconds, goal_source=args.goal_source)
    except (ConfigError, FileNotFoundError) as e:
        print(f"compare: error: {e}", file=sys.stderr)
        sys.exit(2)
    for name in ("stack", "bc", "random"):
        print(f"{name:7s} {report[name]['score_mean']:6.1f} +- {report[name]['score_stderr']:.1f}")
    print(f"BC: {report['bc']['train_steps']} steps in {report['bc']['train_wall_time_s']:.0f} s "
          f"(stack trained {report['stack_train_wall_time_s']:.0f} s, from "
          f"{report['stack_train_wall_time_source']}); "
          f"{os.path.join(args.workdir, BASELINES_FILE)}")


if __name__ == "__main__":
    main()
