"""From an experiment ConfigDict to a trained stack: the boundary between configs and the library.

An experiment file's `get_config()` returns a ConfigDict with
    seed, data (DataConfig fields), stack (StackConfig fields except obs_dim / act_dim / goal_dim,
    which come from the dataset), train (TrainConfig fields), env (EnvConfig), eval (EvalConfig).
`parse_experiment` turns it into typed frozen dataclasses, failing on unknown keys or wrong types.
"""

from __future__ import annotations

import importlib.util
import json
import os
import time
import types
from typing import Any, Callable

import jax
import numpy as np

from dstacks_jax.configs import (ConfigError, DataConfig, ExperimentConfig, StackConfig, from_dict,
                                 to_dict, validate_stack)
from dstacks_jax.data.episodes import Episodes, split_by_episode
from dstacks_jax.data.hdf5 import load_episodes
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.data.windows import WindowedDataset, make_windowed_dataset
from dstacks_jax.loop import fit
from dstacks_jax.stack import DecisionStack
from dstacks_jax.train import TrainState

_DERIVED_STACK_FIELDS = ("obs_dim", "act_dim", "goal_dim")
RESOLVED_CONFIG_FILE = "config.json"


def load_experiment_module(path: str) -> types.ModuleType:
    """The experiment file at `path` as a module (its get_config(arg) builds the ConfigDict)."""
    name = "experiment_" + os.path.splitext(os.path.basename(path))[0].replace("-", "_")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(f"experiment file {path!r} cannot be loaded")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_experiment_config(spec: str) -> Any:
    """The ConfigDict of "file.py" or "file.py:argument", as `--config` reads it."""
    path, _, argument = spec.partition(":")
    module = load_experiment_module(path)
    return module.get_config(argument) if argument else module.get_config()


def parse_experiment(config: Any) -> tuple[ExperimentConfig, dict]:
    """(typed experiment config, stack fields) of an experiment ConfigDict or mapping."""
    values = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    stack_fields = dict(values.pop("stack", {}))
    derived = sorted(set(stack_fields) & set(_DERIVED_STACK_FIELDS))
    if derived:
        raise ConfigError(f"stack.{derived[0]} is taken from the dataset; remove it from the config")
    experiment = from_dict(ExperimentConfig, values)
    # Check the stack keys now (with placeholder sizes) so a typo fails before any data work.
    from_dict(StackConfig, {**stack_fields, "obs_dim": 1, "act_dim": 1, "goal_dim": 1}, "stack")
    return experiment, stack_fields


def load_experiment_episodes(data: DataConfig,
                             progress: Callable[[int, int], None] | None = None) -> Episodes:
    """The dataset of an experiment: an explicit file/folder, else the registry (may generate)."""
    if data.path:
        path = os.path.expanduser(data.path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"data.path={data.path!r} does not exist")
        return load_episodes(path)
    if not data.name:
        raise ConfigError("set data.path (a D4RL .hdf5 file or Minari folder) or data.name")
    from dstacks_jax.datagen import load_dataset
    return load_dataset(data.name, data_dir=data.data_dir or None,
                        num_steps=data.num_steps or None, generate=data.generate,
                        progress=progress)


def build_stack_config(stack_fields: dict, episodes: Episodes) -> StackConfig:
    """StackConfig with the sizes of `episodes` (goal size: 1 for returns, else the goal dims)."""
    goal_kind = stack_fields.get("goal_kind", "return")
    goal_dims = tuple(stack_fields.get("goal_obs_dims", ()))
    goal_dim = 1 if goal_kind == "return" else len(goal_dims)
    if goal_kind == "dataset" and episodes.goals is None:
        raise ConfigError("stack.goal_kind='dataset' but the dataset has no goals (infos/goal)")
    fields = {**stack_fields, "obs_dim": episodes.obs_dim, "act_dim": episodes.act_dim,
              "goal_dim": goal_dim}
    return validate_stack(from_dict(StackConfig, fields, "stack"))


def prepare_datasets(experiment: ExperimentConfig, stack_config: StackConfig, episodes: Episodes
                     ) -> tuple[WindowedDataset, WindowedDataset | None]:
    """Splits by episode, fits the normalisers on the training split, builds device windows."""
    data = experiment.data
    train_episodes, val_episodes = split_by_episode(episodes, data.val_fraction, data.split_seed)
    goal_dims = stack_config.goal_obs_dims or None
    normalizers = fit_data_normalizers(
        train_episodes, data.normalizer, reward_scale=data.reward_scale,
        returns_scale=data.returns_scale, goal_obs_dims=goal_dims)
    window = stack_config.window_length

    def windows(eps):
        return make_windowed_dataset(eps, window, normalizers=normalizers, gamma=data.gamma,
                                     goal_obs_dims=goal_dims if eps.goals is not None else None)

    return windows(train_episodes), (windows(val_episodes) if val_episodes is not None else None)


def occlude_for_env(episodes: Episodes, experiment: ExperimentConfig) -> Episodes:
    """POMDP experiments: drop from the dataset the observation dims the env hides (env.pomdp).

    A dataset that already has the occluded size is taken as occluded; any other size is an error.
    """
    if not experiment.env.pomdp:
        return episodes
    env = _find_wrapper(make_experiment_env(experiment), "kept")
    kept = list(env.kept)
    if episodes.obs_dim == len(kept):
        return episodes
    full = len(kept) + len(env.occluded)
    if episodes.obs_dim != full:
        raise ConfigError(f"env.pomdp={experiment.env.pomdp!r}: the dataset has {episodes.obs_dim} "
                          f"observation dims, expected {full} (full) or {len(kept)} (occluded)")
    return Episodes.from_flat(
        episodes.observations[:, kept], episodes.actions, episodes.rewards, episodes.terminals,
        episodes.timeouts, goals=episodes.goals,
        metadata={**episodes.metadata, "occluded_dims": list(env.occluded)}, source="occluded")


def _find_wrapper(env, attribute: str):
    """The first env in the wrapper chain with `attribute` (None if there is none)."""
    while env is not None:
        if hasattr(type(env), attribute) or attribute in vars(env):
            return env
        env = getattr(env, "env", None)
    return None


def transform_actions_for_env(episodes: Episodes, experiment: ExperimentConfig) -> Episodes:
    """Compositional variants: the env applies force = M a, so the dataset's recorded forces f
    become the actions a = M^-1 f the policy must output in the transformed env."""
    if not experiment.env.action_transform:
        return episodes
    wrapper = _find_wrapper(make_experiment_env(experiment), "transform_action")
    matrix = np.asarray(wrapper.matrix, np.float64)
    if episodes.act_dim != matrix.shape[0]:
        raise ConfigError(f"env.action_transform needs {matrix.shape[0]}-D actions, the dataset "
                          f"has {episodes.act_dim}")
    actions = np.linalg.solve(matrix, episodes.actions.T.astype(np.float64)).T
    return Episodes.from_flat(
        episodes.observations, actions.astype(np.float32), episodes.rewards, episodes.terminals,
        episodes.timeouts, goals=episodes.goals,
        metadata={**episodes.metadata, "action_transform": experiment.env.action_transform},
        source="transformed")


def adapt_dataset_to_env(episodes: Episodes, experiment: ExperimentConfig) -> Episodes:
    """The dataset as the evaluation env presents it: occluded observations, mapped actions."""
    return transform_actions_for_env(occlude_for_env(episodes, experiment), experiment)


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
    episodes = adapt_dataset_to_env(episodes, experiment)
    stack_config = build_stack_config(stack_fields, episodes)
    train_data, val_data = prepare_datasets(experiment, stack_config, episodes)
    stack = DecisionStack(stack_config, train_data.normalizers)
    _write_resolved_config(workdir, experiment, stack_config)
    state = fit(stack, experiment.train, train_data, jax.random.PRNGKey(experiment.seed), workdir,
                validation=val_data, on_log=on_log, progress=show_progress)
    save_learning_curves(workdir)
    return stack, state


def _write_resolved_config(workdir: str, experiment: ExperimentConfig,
                           stack_config: StackConfig) -> None:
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


# ---------------------------------------------------------------------------------------------
# Evaluation

EVAL_FILE = "eval.json"


def env_name_for(experiment: ExperimentConfig) -> str:
    """experiment.env.name, else the env of the dataset name ('hopper-medium' -> 'hopper')."""
    from dstacks_jax.envs import ENV_NAMES

    if experiment.env.name:
        return experiment.env.name
    name = experiment.data.name
    for env_name in sorted(ENV_NAMES, key=len, reverse=True):
        if name == env_name or name.startswith(env_name + "-"):
            return env_name
    raise ConfigError(f"cannot tell the evaluation env from data.name={name!r}; set env.name")


def make_experiment_env(experiment: ExperimentConfig):
    from dstacks_jax import envs

    env_cfg = experiment.env
    options = {}
    if env_cfg.pomdp:
        options["pomdp"] = env_cfg.pomdp
    if env_cfg.action_transform:
        options["action_transform"] = env_cfg.action_transform
    if env_cfg.reward:
        options["reward"] = env_cfg.reward
    if env_cfg.multi_goal:
        options["multi_goal"] = True
    return envs.make(env_name_for(experiment), **options)


def evaluate_stack(stack: DecisionStack, params: dict, experiment: ExperimentConfig,
                   workdir: str | None = None, step: int | None = None, *,
                   progress: bool = False) -> dict:
    """Batched closed-loop evaluation; writes eval.json (and plots) into `workdir` if given, and
    score_mean / score_stderr / return_mean to its TensorBoard log at training `step` if given.

    progress: a bar on stderr over the rollout's time steps (host callbacks from the scan).
    """
    from dstacks_jax.envs.evaluate import make_evaluate
    from dstacks_jax.monitoring.progress import Progress

    env = make_experiment_env(experiment)
    cfg = stack.config
    if env.observation_size != cfg.obs_dim or env.action_size != cfg.act_dim:
        raise ConfigError(
            f"env {env_name_for(experiment)} has observation/action sizes "
            f"({env.observation_size}, {env.action_size}) but the stack was trained on "
            f"({cfg.obs_dim}, {cfg.act_dim})")
    ecfg = experiment.eval
    policy = stack.as_policy(params, ecfg.target_return)
    bar = Progress(ecfg.max_steps or env.episode_length, "evaluate", enabled=progress)
    run = make_evaluate(policy, env, ecfg.num_episodes, max_steps=ecfg.max_steps or None,
                        backend=ecfg.backend, return_trajectories=True,
                        progress=bar if progress else None)
    start = time.perf_counter()
    with bar:
        result = run(jax.random.PRNGKey(ecfg.seed))
    wall = time.perf_counter() - start
    report = {
        "env": env_name_for(experiment), "step": step, "num_episodes": ecfg.num_episodes,
        "eval_seed": ecfg.seed, "backend": result.backend,
        "device": str(jax.devices()[0].device_kind), "wall_time_s": wall,
        "returns": [float(r) for r in result.returns],
        "lengths": [int(n) for n in result.lengths],
        "scores": [float(s) for s in result.scores],
        "score_mean": result.score_mean, "score_stderr": result.score_stderr,
        "return_mean": float(np.mean(result.returns)),
    }
    if workdir is not None:
        os.makedirs(workdir, exist_ok=True)
        with open(os.path.join(workdir, EVAL_FILE), "w") as f:
            json.dump(report, f, indent=2)
        _plot_evaluation(workdir, experiment, result, report)
        if step is not None:
            _log_evaluation(workdir, report)
    return report


def _log_evaluation(workdir: str, report: dict) -> None:
    """eval/score_mean, eval/score_stderr, eval/return_mean at the training step (a new event
    file next to the training ones, without a SessionLog START: it must purge nothing)."""
    from dstacks_jax.loop import TENSORBOARD_DIR
    from dstacks_jax.monitoring.tensorboard import SummaryWriter

    with SummaryWriter(os.path.join(workdir, TENSORBOARD_DIR)) as writer:
        writer.scalars({f"eval/{k}": report[k]
                        for k in ("score_mean", "score_stderr", "return_mean")}, report["step"])


def _plot_evaluation(workdir: str, experiment: ExperimentConfig, result, report: dict) -> None:
    from dstacks_jax.envs import plots

    name = report["env"]
    label = experiment.data.name or name
    fig = plots.plot_score_bars({label: (report["score_mean"], report["score_stderr"])},
                                title=f"{label}: {report['num_episodes']} episodes")
    fig.savefig(os.path.join(workdir, "scores.png"), dpi=100)
    if name.startswith("maze2d") and result.trajectories is not None:
        count = min(experiment.eval.save_trajectories, experiment.eval.num_episodes)
        traj = result.trajectories
        xys = [np.asarray(traj.observations[i, :, :2]) for i in range(count)]
        goals = [np.asarray(traj.goals[i]) for i in range(count)]
        titles = [f"score {report['scores'][i]:.0f}" for i in range(count)]
        fig = plots.plot_rollouts(name, xys, goals, titles)
        fig.savefig(os.path.join(workdir, "rollouts.png"), dpi=100)
