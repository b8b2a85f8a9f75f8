"""Compile time and first-call latency of the evaluation program for a new checkpoint or target.

Three evaluations of one stack (paper sizes by default: observation diffusion U-Net, reward and
action transformers, hopper physics) with random weights: checkpoint A at target return 0.85,
checkpoint B (other weights, same shapes) at 0.85, checkpoint A at 0.7. Two ways to run them:

  closure  `make_evaluate(stack.as_policy(params, target_return), ...)` per evaluation: the
           weights and the target are constants of the jitted rollout, so each one compiles.
  traced   one `make_evaluate(stack.as_param_policy(), ...)` called with
           `stack.planner_inputs(params, target_return)`: weights, normalisers, target return and
           sampling controls are arguments of the jitted rollout, so only the first compiles.

Per evaluation: `first_call_s` (wall seconds of the call, compilation included, ended by
`jax.block_until_ready`), the XLA compilations it ran and their seconds (`jax.monitoring`), then
`repeat_s`, a second call with the same inputs (execution alone). The rollout is short
(`--bench_steps` env steps, `--bench_episodes` episodes, sampler `--bench_sampler`): the compiled
program is the full evaluation's (one `lax.scan` over time), and its size does not depend on the
number of steps, while executing paper-size DDPM plans on a CPU would take hours.

  nice -n 5 python -m benchmarks.planner_compile --preset=paper --bench_modes=traced \
      --out=/tmp/planner_compile_traced.json

results/bench/planner_recompile_cpu_paper.json holds the closure rows measured on the code before
traced inputs existed (the closure path was the only one) and the traced rows after.
"""

from __future__ import annotations

import time

import jax
from absl import app, flags

from benchmarks import common
from dstacks_jax.envs import make
from dstacks_jax.envs.evaluate import make_evaluate
from dstacks_jax.stack import DecisionStack

flags.DEFINE_string("bench_env", "hopper", "Environment (dstacks_jax.envs.make name).")
flags.DEFINE_string("bench_sampler", "ddim5", "Observation sampler: ddpm, ddimN or warmK.")
flags.DEFINE_integer("bench_episodes", 2, "Episodes of every evaluation.")
flags.DEFINE_integer("bench_steps", 2, "Env steps of every evaluation.")
flags.DEFINE_string("bench_modes", "closure,traced", "Which paths to measure, comma separated.")

FLAGS = flags.FLAGS
CASES = (("A", 0.85), ("B", 0.85), ("A", 0.7))


def _timed(fn, *args) -> dict:
    with common.CompileWatch() as watch:
        start = time.perf_counter()
        result = fn(*args)
        jax.block_until_ready(result.returns)
        first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(fn(*args).returns)
    repeat = time.perf_counter() - start
    return dict(first_call_s=first, compiles=watch.count, compile_s=watch.seconds,
                repeat_s=repeat, mean_return=float(result.returns.mean()))


def main(argv) -> None:
    precision = common.start_main(argv)
    env = make(FLAGS.bench_env)
    cfg = common.stack_config(FLAGS.bench_sampler)
    stack = DecisionStack(cfg, common.synthetic_normalizers(cfg))
    checkpoints = {"A": common.random_params(stack.init_params, seed=0),
                   "B": common.random_params(stack.init_params, seed=1)}
    key = jax.random.PRNGKey(0)
    # Every variant runs all bench_steps steps, whenever its episodes end.
    kw = dict(max_steps=FLAGS.bench_steps, backend="cpu", stop_when_done=False)
    modes = common.str_list(FLAGS.bench_modes)
    rows = []
    for mode in modes:
        if mode == "closure":
            for name, target in CASES:
                fn = make_evaluate(stack.as_policy(checkpoints[name], target), env,
                                   FLAGS.bench_episodes, **kw)
                rows.append(dict(mode=mode, checkpoint=name, target_return=target,
                                 **_timed(fn, key)))
                print(rows[-1], flush=True)
        elif mode == "traced":
            fn = make_evaluate(stack.as_param_policy(), env, FLAGS.bench_episodes, **kw)
            for name, target in CASES:
                inputs = stack.planner_inputs(checkpoints[name], target)
                rows.append(dict(mode=mode, checkpoint=name, target_return=target,
                                 **_timed(fn, key, inputs)))
                print(rows[-1], flush=True)
        else:
            raise ValueError(f"--bench_modes entries must be 'closure' or 'traced', got {mode!r}")
    options = common.resolved_options(())
    options.update(bench_env=FLAGS.bench_env, bench_sampler=FLAGS.bench_sampler,
                   bench_episodes=FLAGS.bench_episodes, bench_steps=FLAGS.bench_steps,
                   bench_modes=FLAGS.bench_modes)
    common.write_json(FLAGS.out, "planner_compile", options, {
        "matmul_precision": precision, "env": env.name, "rows": rows})
    print(f"wrote {FLAGS.out}")


if __name__ == "__main__":
    app.run(main)
