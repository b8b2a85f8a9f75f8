"""Closed-loop evaluation of the whole stack: wall time of an evaluation and episodes/s vs seeds.

Part 1: `--eval_episodes` episodes (paper: 15 hopper episodes x 1000 steps) of a Decision Stack
with random weights (observation diffusion U-Net, reward and action transformers, sizes from the
shared presets and flags; normalisers fitted on synthetic episodes), replanning every step, run
as `dstacks_jax.envs.evaluate` runs it: one jitted `lax.scan` over time with the physics inside.
One row per `--eval_samplers` entry: 'ddpm', 'ddimN' or 'warmK' (see benchmarks/sampler.py),
optionally with ':STEPS' to run fewer steps than `--eval_max_steps` (e.g. 'ddpm:100': DDPM-200
replanning costs ~0.9 s per env step on an H200, so 1000 steps do not fit one device call); the
row then also gives the full-length time extrapolated from the time per step (`extrapolated`).
Part 2: episodes/s vs the number of seeds (`--eval_seeds`) with `--sweep_sampler` and the shorter
`--sweep_max_steps`. `--eval_devices=1,all` runs every row on one device and again with the
episodes sharded over all devices (`make_evaluate(..., devices="all")`).

Timing. The warm-up is the ahead-of-time compile (`jit(...).lower(...).compile()`, reported as
`compile_s` = trace + lower + compile wall seconds, `timing.compile_s` = XLA's share), not a run:
running a full evaluation twice would double the device time. Then `--eval_repeats` evaluations
with new keys through the same jitted function, each ended by `jax.block_until_ready`; XLA
compilations and traces after the warm-up are counted and must be 0.

CPU, seconds:
  python -m benchmarks.evaluate --preset=tiny --out=results/bench/evaluate_cpu_tiny.json
GPU, paper sizes:
  python -m benchmarks.evaluate --preset=paper --eval_samplers=ddpm:100,warm20 --out=results/bench/evaluate.json
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any

import jax
import numpy as np
from absl import app, flags

from benchmarks import common
from dstacks_jax.envs import make
from dstacks_jax.envs.evaluate import BACKENDS, RolloutProgram, rollout_program
from dstacks_jax.stack import DecisionStack

EVAL_PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(eval_env="hopper", eval_backend="auto", eval_samplers="ddpm:100,warm20",
                  eval_episodes=15, eval_max_steps=1000, target_return=0.85,
                  eval_seeds="15,64,256,1024", sweep_max_steps=20, sweep_sampler="warm20",
                  eval_devices="1", eval_repeats=1),
    # CPU-sized: hopper through MuJoCo C (compiles in ~1 s), a few steps.
    "tiny": dict(eval_env="hopper", eval_backend="cpu", eval_samplers="ddpm,warm3",
                 eval_episodes=3, eval_max_steps=6, target_return=0.85, eval_seeds="2,4",
                 sweep_max_steps=3, sweep_sampler="warm3", eval_devices="1", eval_repeats=2),
}

flags.DEFINE_string("eval_env", None, "Environment (dstacks_jax.envs.make name).")
flags.DEFINE_enum("eval_backend", None, list(BACKENDS), "Physics backend of the evaluation.")
flags.DEFINE_string("eval_samplers", None, "Observation samplers of part 1: ddpm, ddimN, warmK, "
                    "each optionally ':STEPS' (fewer env steps), comma separated.")
flags.DEFINE_integer("eval_episodes", None, "Episodes (seeds) of part 1.")
flags.DEFINE_integer("eval_max_steps", None, "Env steps per episode of part 1.")
flags.DEFINE_float("target_return", None, "Target return of the stack (scaled units).")
flags.DEFINE_string("eval_seeds", None, "Part 2: numbers of seeds, comma separated ('' = skip).")
flags.DEFINE_integer("sweep_max_steps", None, "Part 2: env steps per episode.")
flags.DEFINE_string("sweep_sampler", None, "Part 2: observation sampler.")
flags.DEFINE_string("eval_devices", None, "'1', 'all' or '1,all': devices of every row.")
flags.DEFINE_integer("eval_repeats", None, "Timed evaluations per row.")

FLAGS = flags.FLAGS
OPTIONS = tuple(EVAL_PRESETS["paper"])


def eval_option(name: str) -> Any:
    """The flag `name` if given, else this script's preset value."""
    value = getattr(FLAGS, name)
    return EVAL_PRESETS[FLAGS.preset][name] if value is None else value


def sampler_specs(text: str, default_steps: int) -> list[tuple[str, int]]:
    """'ddpm:100,warm20' -> [('ddpm', 100), ('warm20', default_steps)]."""
    specs = []
    for entry in common.str_list(text):
        method, _, steps = entry.partition(":")
        if steps and not (steps.isdigit() and int(steps) >= 1):
            raise ValueError(f"--eval_samplers entry {entry!r}: steps after ':' must be an "
                             f"integer >= 1")
        specs.append((method, int(steps) if steps else default_steps))
    if not specs:
        raise ValueError(f"--eval_samplers must name at least one sampler, got {text!r}")
    return specs


def device_settings(text: str) -> list[str | None]:
    """'1,all' -> [None, 'all'] (the `devices` argument of the evaluation)."""
    settings = common.str_list(text)
    bad = [s for s in settings if s not in ("1", "all")]
    if bad or not settings:
        raise ValueError(f"--eval_devices must list '1' and/or 'all', got {text!r}")
    return [None if s == "1" else "all" for s in settings]


def time_rollout(program: RolloutProgram, key: jax.Array, repeats: int
                 ) -> tuple[common.Timing, tuple]:
    """(Timing, last outputs) of `program`: the AOT compile as warm-up, then `repeats` runs."""
    if repeats < 1:
        raise ValueError(f"--eval_repeats must be >= 1, got {repeats}")
    traces = common.TraceCounter()
    rollout = program.jit(traces.wrap)
    keys = [jax.random.fold_in(key, i) for i in range(repeats + 1)]
    with common.CompileWatch() as watch:
        start = time.perf_counter()
        args = jax.block_until_ready(program.prepare(keys[0]))
        rollout.lower(*args).compile()
        warmup_s = time.perf_counter() - start
    traced = traces.count
    times, out = [], None
    with common.CompileWatch() as after:
        for i in range(1, repeats + 1):
            start = time.perf_counter()
            out = jax.block_until_ready(rollout(*program.prepare(keys[i])))
            times.append(time.perf_counter() - start)
    timing = common.Timing(warmup_s=warmup_s, compile_s=watch.seconds, compiles=watch.count,
                           median_s=statistics.median(times), min_s=min(times), max_s=max(times),
                           repeats=repeats, compiles_after_warmup=after.count,
                           traces_after_warmup=traces.count - traced)
    return timing, out


def eval_row(params: Any, normalizers, env, method: str, episodes: int, max_steps: int,
             devices: str | None, key: jax.Array) -> dict[str, Any]:
    """One timed evaluation of the stack with sampler `method`."""
    cfg = common.stack_config(method)
    policy = DecisionStack(cfg, normalizers).as_policy(params, eval_option("target_return"))
    # All max_steps steps run (an untrained stack falls early): the rates divide by them.
    program = rollout_program(policy, env, episodes, max_steps=max_steps,
                              backend=eval_option("eval_backend"), devices=devices,
                              stop_when_done=False)
    timing, (returns, lengths, _) = time_rollout(program, key, eval_option("eval_repeats"))
    run_s, full = timing.median_s, env.episode_length
    step_s = run_s / max_steps
    return dict(
        sampler=method, episodes=episodes, max_steps=max_steps, devices=program.num_devices,
        padded_episodes=program.padded, backend=program.backend, compile_s=timing.warmup_s,
        run_s=run_s, min_s=timing.min_s, max_s=timing.max_s, step_ms=1e3 * step_s,
        env_steps_per_s=episodes * max_steps / run_s, episodes_per_s=episodes / run_s,
        full_episode_length=full, full_evaluation_s=step_s * full,
        full_episodes_per_s=episodes / (step_s * full), extrapolated=max_steps < full,
        mean_return=float(np.mean(np.asarray(returns)[:episodes])),
        mean_length=float(np.mean(np.asarray(lengths)[:episodes])), timing=timing.to_dict())


def main(argv) -> None:
    precision = common.start_main(argv)
    key = jax.random.PRNGKey(0)
    env = make(eval_option("eval_env"))
    base = common.stack_config()
    if (base.obs_dim, base.act_dim) != (env.observation_size, env.action_size):
        raise ValueError(f"--obs_dim/--act_dim ({base.obs_dim}, {base.act_dim}) must match "
                         f"{env.name}'s ({env.observation_size}, {env.action_size})")
    # The sampler does not change the parameters: one random tree serves every row.
    params = common.random_params(DecisionStack(base, None).init_params)
    normalizers = common.synthetic_normalizers(base)
    devices = device_settings(eval_option("eval_devices"))
    specs = sampler_specs(eval_option("eval_samplers"), eval_option("eval_max_steps"))
    episodes = eval_option("eval_episodes")
    evaluations, sweep = [], []
    options = common.resolved_options(())
    options.update({name: eval_option(name) for name in OPTIONS})

    def record(recompiled=None):
        # Rewritten after every row: a device call's time limit keeps what was measured.
        common.write_json(FLAGS.out, "evaluate", options, {
            "matmul_precision": precision, "env": env.name,
            "stack_config": dataclasses.asdict(base), "evaluations": evaluations,
            "sweep": sweep, "recompiled_after_warmup": recompiled})

    for d in devices:
        for method, steps in specs:
            evaluations.append(eval_row(params, normalizers, env, method, episodes, steps, d, key))
            print(f"evaluation row {len(evaluations)} of {len(devices) * len(specs)} done",
                  flush=True)
            record()
    columns = ["sampler", "devices", "episodes", "max_steps", "compile_s", "run_s", "step_ms",
               "env_steps_per_s", "full_evaluation_s", "extrapolated", "mean_length"]
    print(f"\nClosed-loop evaluation ({env.name}, replanning every step)")
    print(common.format_table(evaluations, columns), flush=True)
    seeds = common.int_list(eval_option("eval_seeds"), "eval_seeds") \
        if common.str_list(eval_option("eval_seeds")) else []
    for d in devices:
        for n in seeds:
            sweep.append(eval_row(params, normalizers, env, eval_option("sweep_sampler"), n,
                                  eval_option("sweep_max_steps"), d, key))
            record()
    if sweep:
        print(f"\nEpisodes/s vs seeds ({eval_option('sweep_sampler')}, "
              f"{eval_option('sweep_max_steps')} steps per episode)")
        print(common.format_table(sweep, ["devices", "episodes", "padded_episodes", "compile_s",
                                          "run_s", "episodes_per_s", "env_steps_per_s",
                                          "full_episodes_per_s"]))
    recompiled = [r for r in evaluations + sweep if r["timing"]["compiles_after_warmup"]
                  or r["timing"]["traces_after_warmup"]]
    if recompiled:
        print(f"WARNING: {len(recompiled)} measurement(s) recompiled after warm-up")
    record(len(recompiled))
    print(f"\nwrote {FLAGS.out}")


if __name__ == "__main__":
    app.run(main)
