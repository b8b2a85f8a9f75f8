"""Evaluating a trained stack in an experiment's env: eval.json, plots, TensorBoard scalars."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np

from dstacks_jax.configs import ConfigError, ExperimentConfig
from dstacks_jax.experiment.environment import env_name_for, make_experiment_env
from dstacks_jax.stack import DecisionStack

EVAL_FILE = "eval.json"


def evaluate_stack(stack: DecisionStack, params: dict, experiment: ExperimentConfig,
                   workdir: str | None = None, step: int | None = None, *,
                   progress: bool = False, module_checkpoints: dict | None = None) -> dict:
    """Batched closed-loop evaluation; writes eval.json (and plots) into `workdir` if given, and
    score_mean / score_stderr / return_mean to its TensorBoard log at training `step` if given.

    progress: a bar on stderr over the rollout's time steps (host callbacks from the scan).
    module_checkpoints: {role: checkpoint dir} of a stack assembled from several runs, recorded
    in eval.json.
    """
    from dstacks_jax.envs.evaluate import make_evaluate
    from dstacks_jax.monitoring.progress import Progress

    env = make_experiment_env(experiment)
    check_env_fits(env, stack, experiment)
    experiment = with_resolved_target(experiment, stack)
    ecfg = experiment.eval
    # Weights and target are arguments of the compiled rollout: one compile per stack shape.
    target = ecfg.target_return if stack.config.goal_kind == "return" else None
    bar = Progress(ecfg.max_steps or env.episode_length, "evaluate", enabled=progress)
    run = make_evaluate(stack.as_param_policy(), env, ecfg.num_episodes,
                        max_steps=ecfg.max_steps or None, backend=ecfg.backend,
                        return_trajectories=True, progress=bar if progress else None)
    start = time.perf_counter()
    with bar:
        result = run(jax.random.PRNGKey(ecfg.seed), stack.planner_inputs(params, target))
    report = evaluation_report(experiment, result, step, time.perf_counter() - start,
                               scored_as=env.name, planner=planner_settings(stack),
                               target_return=target)
    if module_checkpoints is not None:
        report["module_checkpoints"] = dict(module_checkpoints)
    if workdir is not None:
        write_evaluation(workdir, experiment, result, report)
    return report


def with_resolved_target(experiment: ExperimentConfig, stack: DecisionStack,
                         episodes=None) -> ExperimentConfig:
    """`experiment` with eval.target_return set from the dataset when eval.target_return_from_data
    asks for it (a return-conditioned stack only): the eval.target_return_quantile of the scaled
    returns-to-go the episodes of the experiment's data start with (`data.start_return`, the
    data config's gamma and returns_scale). Otherwise `experiment` unchanged.

    episodes: the experiment's episodes when the caller has loaded them already (else they are
    loaded here)."""
    ecfg = experiment.eval
    if not ecfg.target_return_from_data or stack.config.goal_kind != "return":
        return experiment
    from dstacks_jax.data.windows import start_return
    from dstacks_jax.experiment.datasets import load_experiment_episodes

    data = experiment.data
    if episodes is None:
        episodes = load_experiment_episodes(data)
    target = start_return(episodes, data.gamma, data.returns_scale, ecfg.target_return_quantile)
    return dataclasses.replace(experiment, eval=dataclasses.replace(ecfg, target_return=target))


# Stack settings that only the planner reads (no trained parameter depends on them). Evaluating a
# checkpoint takes them from the experiment config, so a goal schedule or a sampler can be tried
# on trained weights; every other stack setting is the checkpoint's.
PLANNER_STACK_FIELDS = ("progressive_goal_rate", "goal_hold_radius")
PLANNER_DIFFUSION_FIELDS = ("sampler", "ddim_steps", "warm_start_steps", "temperature",
                            "guidance_weight")


def with_planner_settings(stack: DecisionStack, stack_fields: dict
                          ) -> tuple[DecisionStack, list[str], list[str]]:
    """(the stack with the experiment's planner settings, the settings changed, the other stack
    settings where the experiment differs from the checkpoint, whose values stay the checkpoint's).

    stack_fields: the experiment's stack section (`parse_experiment`). Planner settings are
    PLANNER_STACK_FIELDS and the observation module's PLANNER_DIFFUSION_FIELDS."""
    from dstacks_jax.configs import to_dict, validate_stack

    current = _flatten(to_dict(stack.config))
    wanted = _flatten(json.loads(json.dumps(stack_fields)))  # tuples -> lists, as to_dict
    changed, ignored = [], []
    top, diffusion = {}, {}
    for key, value in wanted.items():
        have = current.get(key, _MISSING)
        if have is _MISSING or have == value:
            continue
        name, field = f"stack.{key}", key.rsplit(".", 1)[-1]
        if key in PLANNER_STACK_FIELDS:
            top[key] = value
        elif key.startswith("observation.diffusion.") and field in PLANNER_DIFFUSION_FIELDS:
            diffusion[field] = value
        else:
            ignored.append(f"{name}={have!r} (the config says {value!r})")
            continue
        changed.append(f"{name}: {have!r} -> {value!r}")
    if not changed:
        return stack, changed, ignored
    config = stack.config
    if diffusion:
        observation = dataclasses.replace(
            config.observation,
            diffusion=dataclasses.replace(config.observation.diffusion, **diffusion))
        config = dataclasses.replace(config, observation=observation)
    config = validate_stack(dataclasses.replace(config, **top))
    return DecisionStack(config, stack.normalizers), changed, ignored


_MISSING = object()


def _flatten(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def check_env_fits(env, stack: DecisionStack, experiment: ExperimentConfig) -> None:
    """ConfigError unless the env's observation / action sizes are the stack's."""
    cfg = stack.config
    if env.observation_size != cfg.obs_dim or env.action_size != cfg.act_dim:
        raise ConfigError(
            f"env {env_name_for(experiment)} has observation/action sizes "
            f"({env.observation_size}, {env.action_size}) but the stack was trained on "
            f"({cfg.obs_dim}, {cfg.act_dim})")


def planner_settings(stack: DecisionStack) -> dict:
    """The planner-only settings a rollout used ({"progressive_goal_rate": ..., "observation":
    {"diffusion": {"sampler": ...}}}, as in config.json's stack section). `dstacks evaluate`
    may change them from the checkpoint's, so eval.json records them."""
    from dstacks_jax.configs import to_dict

    config = to_dict(stack.config)
    settings = {key: config[key] for key in ("goal_inpaint",) + PLANNER_STACK_FIELDS}
    if config["observation"]["kind"] == "diffusion":
        diffusion = config["observation"]["diffusion"]
        settings["observation"] = {"diffusion": {key: diffusion[key]
                                                 for key in PLANNER_DIFFUSION_FIELDS}}
    return settings


def evaluation_report(experiment: ExperimentConfig, result, step: int | None,
                      wall_time_s: float, scored_as: str, planner: dict | None = None,
                      target_return: float | None = None) -> dict:
    """The eval.json record of one EvalResult: per-episode returns, lengths and scores, their
    mean and standard error, and what produced them (training seed, evaluation seed, device,
    library versions, and for a stack the planner settings used, `planner_settings`).
    scored_as: the env name whose D4RL reference returns gave the scores (e.g.
    maze2d-umaze-dense). target_return: the scaled return a return-conditioned stack was asked
    for (recorded with whether it came from the data)."""
    from dstacks_jax.report import library_versions

    ecfg = experiment.eval
    report = {
        "env": env_name_for(experiment), "scored_as": scored_as, "step": step,
        "seed": experiment.seed, "num_episodes": ecfg.num_episodes,
        "eval_seed": ecfg.seed, "backend": result.backend,
        "device": str(jax.devices()[0].device_kind), "wall_time_s": wall_time_s,
        "versions": library_versions(),
        "returns": [float(r) for r in result.returns],
        "lengths": [int(n) for n in result.lengths],
        "scores": [float(s) for s in result.scores],
        "score_mean": result.score_mean, "score_stderr": result.score_stderr,
        "return_mean": float(np.mean(result.returns)),
    }
    if planner is not None:
        report["planner"] = planner
    if target_return is not None:
        report["target_return"] = target_return
        report["target_return_from_data"] = ecfg.target_return_from_data
        if ecfg.target_return_from_data:
            report["target_return_quantile"] = ecfg.target_return_quantile
    report.update(maze2d_goal_reaching(report["env"], result))
    return report


def maze2d_goal_reaching(env_name: str, result) -> dict:
    """{"goal_reaching": ...} (envs.maze2d.goal_reaching) for a Maze2D rollout that kept its
    trajectories, else {}."""
    if not env_name.startswith("maze2d") or result.trajectories is None:
        return {}
    from dstacks_jax.envs.maze2d import goal_reaching

    traj = result.trajectories
    return {"goal_reaching": goal_reaching(np.asarray(traj.observations[..., :2]),
                                           np.asarray(traj.goals), np.asarray(result.lengths))}


def write_evaluation(workdir: str, experiment: ExperimentConfig, result, report: dict) -> None:
    """eval.json and plots into `workdir`; the TensorBoard scalars when report['step'] is set."""
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, EVAL_FILE), "w") as f:
        json.dump(report, f, indent=2)
    _plot_evaluation(workdir, experiment, result, report)
    if report["step"] is not None:
        _log_evaluation(workdir, report)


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
