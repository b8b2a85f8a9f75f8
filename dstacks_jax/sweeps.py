"""Sweeps of a stack's evaluation over target returns or guidance weights, in one program.

S values x N episodes run as S * N episodes of one compiled rollout
(`envs.make_sweep_evaluate`), every value on the same N episode seeds. `run_sweep` writes
sweep_<name>.json (the numbers) and sweep_<name>.png (score vs value) into a work dir.
"""

from __future__ import annotations

import json
import os
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

from dstacks_jax.configs import ConfigError
from dstacks_jax.stack import DecisionStack, PlannerInputs

SWEEPS = ("target_return", "guidance_weight")


def sweep_inputs(stack: DecisionStack, params: dict, sweep: str, values: Sequence[float],
                 target_return: float | None = None) -> tuple[PlannerInputs, PlannerInputs]:
    """(inputs with the batch of `values` in place, their sweep axes) for make_sweep_evaluate.

    target_return sweeps the stack's target (scaled units; return-conditioned stacks only);
    guidance_weight sweeps the observation module's guidance weight at `target_return`.
    """
    values = jnp.asarray(values, jnp.float32)
    if values.ndim != 1 or values.shape[0] < 1:
        raise ConfigError(f"a sweep needs a list of at least one value, got {values.shape}")
    if sweep == "target_return":
        if stack.config.goal_kind != "return":
            raise ConfigError(f"sweep target_return needs a return-conditioned stack; this one "
                              f"has stack.goal_kind={stack.config.goal_kind!r}")
        inputs = stack.planner_inputs(params, values)
        axes = inputs.replace(params=None, normalizers=None, target_return=0, controls=None)
        return inputs, axes
    if sweep == "guidance_weight":
        if stack.config.observation.kind != "diffusion":
            raise ConfigError("sweep guidance_weight needs a diffusion observation module; this "
                              f"stack's is observation.kind={stack.config.observation.kind!r}")
        if not stack.config.observation.diffusion.use_guidance:
            raise ConfigError("sweep guidance_weight: the observation module samples without "
                              "guidance (observation.diffusion.use_guidance=False), so the "
                              "weight has no effect")
        controls = stack.controls()
        weights = dict(controls.guidance_weight, observation=values)
        inputs = stack.planner_inputs(params, target_return,
                                      controls.replace(guidance_weight=weights))
        weight_axes = {role: (0 if role == "observation" else None) for role in weights}
        axes = inputs.replace(params=None, normalizers=None, target_return=None,
                              controls=controls.replace(guidance_weight=weight_axes,
                                                        temperature=None))
        return inputs, axes
    raise ConfigError(f"--sweep must be one of {SWEEPS}, got {sweep!r}")


def plot_sweep(values: Sequence[float], means: Sequence[float], stderrs: Sequence[float],
               xlabel: str, title: str = "") -> Figure:
    """Score (mean +- standard error) vs the swept value."""
    fig = Figure(figsize=(5, 3.5))
    ax = fig.add_subplot(1, 1, 1)
    ax.errorbar(values, means, yerr=stderrs, marker="o", capsize=3)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("normalised score")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def run_sweep(stack: DecisionStack, params: dict, env, sweep: str, values: Sequence[float], *,
              num_episodes: int, key: jax.Array, target_return: float | None = None,
              max_steps: int | None = None, backend: str = "auto", workdir: str | None = None,
              label: str = "") -> dict:
    """Evaluates the sweep in one program; writes sweep_<sweep>.json / .png into `workdir`."""
    from dstacks_jax.envs.evaluate import make_sweep_evaluate

    inputs, axes = sweep_inputs(stack, params, sweep, values, target_return)
    evaluate = make_sweep_evaluate(stack.as_param_policy(), env, num_episodes, axes,
                                   max_steps=max_steps, backend=backend)
    start = time.perf_counter()
    results = evaluate(key, inputs)
    wall = time.perf_counter() - start
    rows = [{"value": float(v), "score_mean": r.score_mean, "score_stderr": r.score_stderr,
             "return_mean": float(np.mean(r.returns)),
             "returns": [float(x) for x in r.returns], "scores": [float(x) for x in r.scores],
             "lengths": [int(n) for n in r.lengths]} for v, r in zip(values, results)]
    report = {"sweep": sweep, "env": getattr(env, "name", ""), "num_episodes": num_episodes,
              "target_return": None if sweep == "target_return" else target_return,
              "backend": results[0].backend, "device": str(jax.devices()[0].device_kind),
              "wall_time_s": wall, "values": rows}
    if workdir is not None:
        os.makedirs(workdir, exist_ok=True)
        with open(os.path.join(workdir, f"sweep_{sweep}.json"), "w") as f:
            json.dump(report, f, indent=2)
        name = label or report["env"]
        fig = plot_sweep([r["value"] for r in rows], [r["score_mean"] for r in rows],
                         [r["score_stderr"] for r in rows], sweep.replace("_", " "),
                         f"{name}: {num_episodes} episodes per value")
        fig.savefig(os.path.join(workdir, f"sweep_{sweep}.png"), dpi=100)
    return report


def parse_values(text: str) -> list[float]:
    """'0.5,0.7,0.9' -> [0.5, 0.7, 0.9]; ConfigError naming --values otherwise."""
    try:
        values = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--values must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise ConfigError("--values must list at least one number")
    return values


def sweep_workdir(experiment, workdir: str, sweep: str, values: Sequence[float]) -> dict:
    """The sweep of the latest checkpoint in `workdir` with the experiment's env and eval
    settings (episodes per value, seed, backend, max_steps, target return of a guidance sweep);
    writes sweep_<sweep>.json / .png into `workdir`."""
    from dstacks_jax.checkpoints import load_checkpoint, stack_params
    from dstacks_jax.experiment.environment import env_name_for, make_experiment_env

    stack, state, _, _ = load_checkpoint(os.path.join(workdir, "checkpoints"))
    env = make_experiment_env(experiment)
    cfg = stack.config
    if env.observation_size != cfg.obs_dim or env.action_size != cfg.act_dim:
        raise ConfigError(
            f"env {env_name_for(experiment)} has observation/action sizes "
            f"({env.observation_size}, {env.action_size}) but the stack was trained on "
            f"({cfg.obs_dim}, {cfg.act_dim})")
    if sweep == "guidance_weight":
        from dstacks_jax.experiment.evaluation import with_resolved_target
        experiment = with_resolved_target(experiment, stack)
    ecfg = experiment.eval
    target = ecfg.target_return if cfg.goal_kind == "return" else None
    return run_sweep(stack, stack_params(state, ecfg.use_ema), env, sweep, values,
                     num_episodes=ecfg.num_episodes, key=jax.random.PRNGKey(ecfg.seed),
                     target_return=target, max_steps=ecfg.max_steps or None,
                     backend=ecfg.backend, workdir=workdir,
                     label=experiment.data.name or env_name_for(experiment))


__all__ = ["SWEEPS", "parse_values", "plot_sweep", "run_sweep", "sweep_inputs", "sweep_workdir"]
