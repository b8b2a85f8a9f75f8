"""Score retention of fast samplers on a TRAINED stack: the same checkpoint evaluated with its
observation module sampled by full DDPM, DDIM-N and warm start K, on the same seeds.

Reports, per sampler: normalised score mean / stderr, its ratio to the full-DDPM score, denoiser
calls per env step, and the wall time of the evaluation (one call, compiled ahead of time so
that the timing holds no compilation and a long DDPM evaluation runs once). The model is
whatever the checkpoint holds (e.g. the quickstart's x0-prediction U-Net trained with 20 steps).

  dstacks run --config experiments/quickstart.py --workdir /tmp/qs
  python -m benchmarks.retention --run_workdir=/tmp/qs --run_config=experiments/quickstart.py \\
      --retention_samplers=ddpm,warm4,warm2,ddim5,ddim2 --out=/tmp/retention.json
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import jax
from absl import app, flags

from benchmarks import common
from dstacks_jax.checkpoints import load_checkpoint, stack_params
from dstacks_jax.experiment.environment import make_experiment_env
from dstacks_jax.experiment.spec import load_experiment_config, parse_experiment
from dstacks_jax.stack import DecisionStack

flags.DEFINE_string("run_workdir", None, "Work directory of a trained run (its checkpoints/).")
flags.DEFINE_string("run_config", "experiments/quickstart.py",
                    "The run's experiment file (env and evaluation settings).")
flags.DEFINE_string("retention_samplers", "ddpm,warm4,warm2,ddim5,ddim2",
                    "Samplers: ddpm (all steps), ddimN, warmK; the first is the reference.")
flags.DEFINE_integer("retention_episodes", None,
                     "Evaluation episodes (default: the experiment's).")

FLAGS = flags.FLAGS


def with_sampler(stack: DecisionStack, method: str) -> DecisionStack:
    """The same stack and normalisers with the observation module's sampler replaced."""
    cfg = stack.config
    diffusion = cfg.observation.diffusion
    variant = common.diffusion_variant(method, diffusion.num_steps)
    observation = dataclasses.replace(cfg.observation,
                                      diffusion=dataclasses.replace(diffusion, **variant))
    return DecisionStack(dataclasses.replace(cfg, observation=observation), stack.normalizers)


def denoiser_calls(stack: DecisionStack) -> int:
    d = stack.config.observation.diffusion
    return d.warm_start_steps or (d.ddim_steps if d.sampler == "ddim" else d.num_steps)


def retention_rows(stack: DecisionStack, params: Any, env, num_episodes: int, seed: int,
                   samplers: list[str], target_return: float,
                   max_steps: int | None = None) -> list[dict[str, Any]]:
    """One row per sampler, evaluated on the same seeds; ratio is to the first sampler."""
    from dstacks_jax.envs.evaluate import make_evaluate

    rows = []
    for method in samplers:
        variant = with_sampler(stack, method)
        # All max_steps steps run for every sampler, so their timings compare.
        run = make_evaluate(variant.as_policy(params, target_return), env, num_episodes,
                            max_steps=max_steps, stop_when_done=False)
        key = jax.random.PRNGKey(seed)
        compile_s = run.precompile(key)
        start = time.perf_counter()
        result = run(key)
        jax.block_until_ready(result.returns)
        rows.append(dict(sampler=method, denoiser_calls=denoiser_calls(variant),
                         score_mean=result.score_mean, score_stderr=result.score_stderr,
                         eval_s=time.perf_counter() - start, compile_s=compile_s))
    for row in rows:
        row["score_ratio"] = row["score_mean"] / rows[0]["score_mean"]
        row["speedup"] = rows[0]["eval_s"] / row["eval_s"]
    return rows


def main(argv) -> None:
    del argv
    if not FLAGS.out or not FLAGS.run_workdir:
        raise app.UsageError("--run_workdir and --out are required")
    stack, state, _, meta = load_checkpoint(os.path.join(FLAGS.run_workdir, "checkpoints"))
    if stack.config.observation.kind != "diffusion":
        raise app.UsageError("the checkpoint's observation module is not a diffusion model")
    experiment, _ = parse_experiment(load_experiment_config(FLAGS.run_config))
    episodes = FLAGS.retention_episodes or experiment.eval.num_episodes
    rows = retention_rows(stack, stack_params(state, experiment.eval.use_ema),
                          make_experiment_env(experiment), episodes, experiment.eval.seed,
                          common.str_list(FLAGS.retention_samplers), experiment.eval.target_return)
    print(f"device: {common.device_info()}; checkpoint step {meta['step']}; {episodes} episodes")
    print(common.format_table(rows, ["sampler", "denoiser_calls", "score_mean", "score_stderr",
                                     "score_ratio", "eval_s", "speedup"]))
    common.write_json(FLAGS.out, "retention", {
        "run_workdir": FLAGS.run_workdir, "run_config": FLAGS.run_config,
        "samplers": FLAGS.retention_samplers,
        "retention_episodes": episodes}, {"checkpoint_step": meta["step"], "rows": rows})
    print(f"wrote {FLAGS.out}")


if __name__ == "__main__":
    app.run(main)
