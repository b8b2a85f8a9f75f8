"""Train throughput of S training seeds in one program versus S separate runs; step times of
experiment configurations.

One program: `make_train_step(..., over_seeds=True)`'s step, the fused three-module step
vmapped over a seed-stacked TrainState (`init_seed_states`), one jitted call per step for all S
seeds. Separate runs: S single-seed fused steps (`make_train_step`'s) called one after another,
each ended by `jax.block_until_ready` (S runs sharing the machine one after the other take that
long per step of all of them). Throughput: seed-steps per second, S / seconds per step of all.

Model: the stack and train.batch_size of each experiment (--experiments, "file.py:argument"
specs separated by ';'; default the quickstart), trained on synthetic episodes of its env's
sizes (the timing does not depend on the data's values). Every program is compiled and warmed
up first (excluded from the timings); then the timed calls of all rows are INTERLEAVED, one call
of each row per round, so that a machine whose load drifts (a shared CPU) slows every row alike:
the ratios between rows are the robust numbers. The load average is recorded.

    python -m benchmarks.seeds --seeds=1,2,4 \
        --out=results/bench/seeds_in_one_program_quickstart_cpu.json
    python -m benchmarks.seeds --seeds=1 --modes=separate \\
        --experiments="experiments/quickstart.py;experiments/maze2d.py:medium,budget=cpu" --out=...
"""

from __future__ import annotations

import dataclasses
import os
import statistics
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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
flags.DEFINE_string("seeds", "1,2,4", "Numbers of seeds S to time, comma separated.")
flags.DEFINE_string("modes", "one_program,separate", "one_program and / or separate.")
flags.DEFINE_string("experiments", os.path.join(ROOT, "experiments", "quickstart.py"),
                    "Experiment specs (file.py[:argument]) whose stack and batch size are "
                    "timed, separated by ';'.")
flags.DEFINE_integer("seed_repeats", 5, "Timed rounds (one call of every row each).")

FLAGS = flags.FLAGS
MODES = ("one_program", "separate")


def setup(spec: str):
    """(stack, train config with one step per call, synthetic dataset) of an experiment."""
    experiment, stack_fields = parse_experiment(load_experiment_config(spec))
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


class Row:
    """One timed configuration: call() runs one step of all its seeds and waits for them."""

    def __init__(self, spec: str, mode: str, num_seeds: int, call: Callable[[], None],
                 batch_size: int):
        self.spec, self.mode, self.num_seeds, self.call = spec, mode, num_seeds, call
        self.batch_size = batch_size
        self.warmup_s = 0.0
        self.times: list[float] = []


def one_program_row(spec, stack, tcfg, dataset, initial, num_seeds, traces) -> Row:
    step = jax.jit(traces.wrap(jax.vmap(make_fused_step(stack, tcfg), in_axes=(0, None))),
                   donate_argnums=(0,))
    # A copy of the first num_seeds seeds (the step donates its input).
    carry = {"state": jax.tree_util.tree_map(lambda x: jnp.copy(x[:num_seeds]), initial)}

    def call():
        carry["state"], metrics = step(carry["state"], dataset)
        jax.block_until_ready((carry["state"], metrics))

    return Row(spec, "one_program", num_seeds, call, tcfg.batch_size)


def separate_row(spec, tcfg, dataset, initial, num_seeds, step) -> Row:
    """`step`: the single-seed jitted step, shared by the rows of every S (the same program)."""
    # Copies; seed s = init_train_state(PRNGKey(s)) (init_seed_states' slices).
    states = [jax.tree_util.tree_map(jnp.copy, seed_state(initial, s)) for s in range(num_seeds)]

    def call():
        for s in range(num_seeds):
            states[s], metrics = step(states[s], dataset)
            jax.block_until_ready((states[s], metrics))

    return Row(spec, "separate", num_seeds, call, tcfg.batch_size)


def main(argv) -> None:
    common.start_main(argv)
    counts = common.int_list(FLAGS.seeds, "seeds")
    modes = [m for m in common.str_list(FLAGS.modes)]
    bad = sorted(set(modes) - set(MODES))
    if bad or not modes:
        raise app.UsageError(f"--modes: expected some of {list(MODES)}, got {FLAGS.modes!r}")
    specs = [s.strip() for s in FLAGS.experiments.split(";") if s.strip()]
    traces = common.TraceCounter()
    rows, stacks = [], {}
    start = time.perf_counter()
    with common.CompileWatch() as compile_watch:
        for spec in specs:
            stack, tcfg, dataset = setup(spec)
            stacks[spec] = to_dict(stack.config)
            # One init for all rows: seed s's state is init_train_state(PRNGKey(s)) in each.
            keys = jnp.stack([jax.random.PRNGKey(s) for s in range(max(counts))])
            initial = init_seed_states(stack, tcfg, keys)
            single = jax.jit(traces.wrap(make_fused_step(stack, tcfg)), donate_argnums=(0,))
            for num_seeds in counts:
                if "one_program" in modes:
                    rows.append(one_program_row(spec, stack, tcfg, dataset, initial, num_seeds,
                                                traces))
                if "separate" in modes:
                    rows.append(separate_row(spec, tcfg, dataset, initial, num_seeds, single))
        for row in rows:  # warm-up: compiles (the first of each program) and runs once
            begin = time.perf_counter()
            for _ in range(FLAGS.warmup):
                row.call()
            row.warmup_s = time.perf_counter() - begin
            print(f"warmed up {row.mode} S={row.num_seeds} {row.spec}: {row.warmup_s:.1f} s",
                  flush=True)
    traced = traces.count
    load_before = os.getloadavg()
    with common.CompileWatch() as timed_watch:
        for _ in range(FLAGS.seed_repeats):
            for row in rows:
                begin = time.perf_counter()
                row.call()
                row.times.append(time.perf_counter() - begin)
    load_after = os.getloadavg()
    records = []
    for row in rows:
        step_s = statistics.median(row.times)
        records.append({"experiment": row.spec, "mode": row.mode, "seeds": row.num_seeds,
                        "batch_size": row.batch_size, "step_s": step_s,
                        "min_s": min(row.times), "max_s": max(row.times),
                        "seed_steps_per_s": row.num_seeds / step_s, "warmup_s": row.warmup_s})
    for record in records:
        alone = [r for r in records if r["experiment"] == record["experiment"]
                 and r["seeds"] == record["seeds"] and r["mode"] == "separate"]
        if alone:
            record["speedup_over_separate"] = alone[0]["step_s"] / record["step_s"]
    print(common.format_table(records, ["experiment", "mode", "seeds", "step_s",
                                        "seed_steps_per_s", "speedup_over_separate"]))
    common.write_json(FLAGS.out, "seeds", {
        "seeds": counts, "modes": modes, "experiments": specs, "repeats": FLAGS.seed_repeats,
        "warmup": FLAGS.warmup}, {
        "stacks": stacks, "rows": records, "wall_s": time.perf_counter() - start,
        "compiles_before_timing": compile_watch.count,
        "compiles_after_warmup": timed_watch.count, "traces_after_warmup": traces.count - traced,
        # The machine may be shared: its load while timing qualifies the absolute numbers.
        "load_average_timing_start": list(load_before),
        "load_average_timing_end": list(load_after)})


if __name__ == "__main__":
    app.run(main)
