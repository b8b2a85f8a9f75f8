"""Train throughput of S training seeds in one program versus S separate runs.

One program: `make_train_step(..., over_seeds=True)`, the fused three-module step vmapped over a
seed-stacked TrainState (`init_seed_states`), one jitted call per step for all S seeds. Separate
runs: S single-seed fused steps (`make_train_step`) called one after another, each ended by
`jax.block_until_ready` (S runs sharing one machine one after the other take that long per
step of all of them). Throughput is seed-steps per second (S / seconds per step of all seeds).

Model: the stack and train.batch_size of an experiment (--experiment, default the quickstart,
experiments/quickstart.py; any "file.py:argument"), trained on synthetic episodes of its env's
sizes (the timing does not depend on the data's values). Warm-up (compilation) is timed apart
and excluded. With --seeds=1 it is also the step time that the CPU budgets of the experiment
files are sized from.

    python -m benchmarks.seeds --seeds=1,2,4 --out=results/bench/seeds_quickstart_cpu.json
    python -m benchmarks.seeds --seeds=3 --experiment=experiments/maze2d.py:medium,budget=cpu \
        --out=...
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
from absl import app, flags

from benchmarks import common
from dstacks_jax.configs import to_dict
from dstacks_jax.data.normalizers import fit_data_normalizers
from dstacks_jax.data.windows import make_windowed_dataset
from dstacks_jax.experiment.environment import make_experiment_env
from dstacks_jax.experiment.spec import (build_stack_config, load_experiment_config,
                                         parse_experiment)
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes
from dstacks_jax.train import init_seed_states, make_fused_step, seed_state

flags.DEFINE_string("seeds", "1,2,4", "Numbers of seeds S to time, comma separated.")
flags.DEFINE_string("experiment", os.path.join(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))), "experiments", "quickstart.py"),
    "Experiment file whose stack and train.batch_size are timed.")
flags.DEFINE_integer("seed_repeats", 5, "Timed steps per measurement.")

FLAGS = flags.FLAGS


def _setup():
    experiment, stack_fields = parse_experiment(load_experiment_config(FLAGS.experiment))
    env = make_experiment_env(experiment)  # the sizes the stack sees (occluded, transformed)
    goal_kind = stack_fields.get("goal_kind", "return")
    goal_dim = 0 if goal_kind == "return" else len(stack_fields.get("goal_obs_dims", ()))
    length = max(300, 2 * stack_fields.get("obs_horizon", 100))
    episodes = synthetic_episodes(num_episodes=20, length=length, obs_dim=env.observation_size,
                                  act_dim=env.action_size, goal_dim=goal_dim)
    stack_config = build_stack_config(stack_fields, episodes)
    goal_dims = stack_config.goal_obs_dims or None
    normalizers = fit_data_normalizers(episodes, experiment.data.normalizer,
                                       reward_scale=experiment.data.reward_scale,
                                       returns_scale=experiment.data.returns_scale,
                                       goal_obs_dims=goal_dims)
    dataset = make_windowed_dataset(episodes, stack_config.window_length,
                                    normalizers=normalizers, goal_obs_dims=goal_dims,
                                    gamma=experiment.data.gamma)
    # One step per call, as the training loop dispatches on the CPU.
    tcfg = dataclasses.replace(experiment.train, steps_per_call=1, log_every=1,
                               checkpoint_every=1)
    return DecisionStack(stack_config, normalizers), tcfg, dataset


def bench_one_program(stack, tcfg, dataset, initial, num_seeds: int,
                      repeats: int) -> common.Timing:
    """initial: seed-stacked initial states of at least `num_seeds` seeds (the first ones run)."""
    traces = common.TraceCounter()
    step = jax.jit(traces.wrap(jax.vmap(make_fused_step(stack, tcfg), in_axes=(0, None))),
                   donate_argnums=(0,))
    carry = {"state": jax.tree_util.tree_map(lambda x: jnp.copy(x[:num_seeds]), initial)}

    def run(i):
        carry["state"], metrics = step(carry["state"], dataset)
        return carry["state"], metrics

    return common.measure(run, repeats, FLAGS.warmup, traces)


def bench_separate(dataset, initial, num_seeds: int, repeats: int, step: Callable,
                   traces: common.TraceCounter) -> common.Timing:
    """One call = one step of each of `num_seeds` single-seed runs, one after another. `step`
    is the single-seed jitted step (compiled once for every S: the runs are the same program)."""
    # Copies (the step donates its input); seed s = init_train_state(PRNGKey(s)).
    states = [jax.tree_util.tree_map(jnp.copy, seed_state(initial, s)) for s in range(num_seeds)]

    def run(i):
        out = None
        for s in range(num_seeds):
            states[s], metrics = step(states[s], dataset)
            out = jax.block_until_ready((states[s], metrics))
        return out

    return common.measure(run, repeats, FLAGS.warmup, traces)


def _keys(num_seeds: int) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(s) for s in range(num_seeds)])


def main(argv) -> None:
    common.start_main(argv)
    counts = common.int_list(FLAGS.seeds, "seeds")
    stack, tcfg, dataset = _setup()
    rows = []
    load_before = os.getloadavg()
    start = time.perf_counter()
    separate_traces = common.TraceCounter()
    separate_step = jax.jit(separate_traces.wrap(make_fused_step(stack, tcfg)),
                            donate_argnums=(0,))
    # One init for all: seed s's state is init_train_state(PRNGKey(s)) in every row.
    initial = init_seed_states(stack, tcfg, _keys(max(counts)))
    for num_seeds in counts:
        for mode in ("one_program", "separate"):
            if mode == "one_program":
                timing = bench_one_program(stack, tcfg, dataset, initial, num_seeds,
                                           FLAGS.seed_repeats)
            else:
                timing = bench_separate(dataset, initial, num_seeds, FLAGS.seed_repeats,
                                        separate_step, separate_traces)
            row = {"seeds": num_seeds, "mode": mode, "batch_size": tcfg.batch_size,
                   "step_s": timing.median_s, "seed_steps_per_s": num_seeds / timing.median_s,
                   "warmup_s": timing.warmup_s, "timing": timing.to_dict()}
            rows.append(row)
            print(common.format_table([row], ["seeds", "mode", "step_s", "seed_steps_per_s",
                                              "warmup_s"]), flush=True)
    for row in rows:
        alone = next(r for r in rows if r["seeds"] == row["seeds"] and r["mode"] == "separate")
        row["speedup_over_separate"] = alone["step_s"] / row["step_s"]
    print(common.format_table(rows, ["seeds", "mode", "step_s", "seed_steps_per_s",
                                     "speedup_over_separate"]))
    common.write_json(FLAGS.out, "seeds", {"seeds": counts, "experiment": FLAGS.experiment,
                                           "repeats": FLAGS.seed_repeats, "warmup": FLAGS.warmup}, {
        "stack": to_dict(stack.config),
        "rows": rows, "wall_s": time.perf_counter() - start,
        # The machine may be shared: its load while timing qualifies the numbers.
        "load_average_before": list(load_before), "load_average_after": list(os.getloadavg())})


if __name__ == "__main__":
    app.run(main)
