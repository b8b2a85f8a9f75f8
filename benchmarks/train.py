"""Train steps per second: the fused three-module step versus the modules stepped one by one.

Fused: `dstacks_jax.train.make_fused_step` (one jitted program updating the observation
diffusion, reward transformer and action transformer; `--steps_per_call` steps per call).
Sequential baseline: `make_separate_steps`, each module's jitted step called after the other with
`jax.block_until_ready` after each (how a one-module-at-a-time trainer runs). Both sample their
batches on device from a synthetic hopper-shaped dataset. Each fused row has its floor:
max(FLOPs of one step / matmul rate, 2 x train-state bytes / bandwidth).

CPU, seconds:
  python -m benchmarks.train --preset=tiny --out=results/bench/train_cpu_tiny.json
GPU, paper sizes:
  python -m benchmarks.train --preset=paper --out=results/bench/train_h100.json
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
from absl import app, flags
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from benchmarks import common
from dstacks_jax.configs import OptimizerConfig, StackConfig, TrainConfig
from dstacks_jax.data.windows import WindowedDataset
from dstacks_jax.stack import DecisionStack
from dstacks_jax.testing import synthetic_episodes, tiny_dataset
from dstacks_jax.train import (TrainState, data_mesh, init_train_state, make_fused_step,
                               make_module_parallel_step, make_separate_steps)

flags.DEFINE_string("train_batch_sizes", None, "Batch sizes of the train step, comma separated.")
flags.DEFINE_integer("steps_per_call", None, "Fused train steps per jitted call (lax.scan).")
flags.DEFINE_integer("num_episodes", None, "Synthetic episodes in the dataset.")
flags.DEFINE_integer("episode_length", None, "Steps per synthetic episode.")
flags.DEFINE_enum("train_dtype", None, ["float32", "bfloat16"], "Compute dtype of all modules.")
flags.DEFINE_integer("pipeline_calls", 10, "Also time this many fused calls dispatched back to "
                     "back, waiting once at the end (as the training loop runs); 0: skip.")
flags.DEFINE_bool("sequential", True, "Also time the three module steps one after another.")
flags.DEFINE_string("train_devices", "1", "'1', 'all' or '1,all': 'all' adds, per batch size, "
                    "the fused step data-parallel over all devices and the module-parallel "
                    "step (each module on its own device), with their scaling over one device.")

FLAGS = flags.FLAGS
OPTIONS = ("train_batch_sizes", "steps_per_call", "num_episodes", "episode_length", "train_dtype")


def train_config(batch: int, steps_per_call: int) -> TrainConfig:
    # ema_start 0: the EMA path the long run takes is the one timed.
    opt = OptimizerConfig(learning_rate=2e-4, ema_start=0)
    return TrainConfig(steps=steps_per_call, batch_size=batch, observation=opt, reward=opt,
                       action=opt, log_every=steps_per_call, checkpoint_every=steps_per_call,
                       steps_per_call=steps_per_call)


def bench_fused(stack: DecisionStack, tcfg: TrainConfig, dataset: WindowedDataset,
                state: TrainState, repeats: int, warmup: int,
                mesh: Mesh | None = None) -> tuple[common.Timing, dict | None]:
    """(timing of one call of the fused step (`tcfg.steps_per_call` steps), the pipelined
    timing or None), state threaded (a copy of `state`: the step donates its input); with
    `mesh`, data-parallel over it (state and dataset replicated, the batch sharded)."""
    traces = common.TraceCounter()
    # The library's fused step, jitted here with a trace counter and the same donation; several
    # steps per call are one lax.scan, as make_train_step does off the CPU. (A scan even of one
    # step made the paper-size step 38x slower on the CPU: 188.6 s against 4.9 s for the three
    # module steps one after another; XLA:CPU's backward convolutions inside a loop.)
    one_step = make_fused_step(stack, tcfg, mesh)
    if mesh is not None:
        replicated = NamedSharding(mesh, PartitionSpec())
        state, dataset = jax.device_put((state, dataset), replicated)

    def fused(state, data):
        if tcfg.steps_per_call == 1:  # One step is a plain call in the library too.
            return one_step(state, data)
        state, metrics = jax.lax.scan(lambda s, _: one_step(s, data), state, None,
                                      length=tcfg.steps_per_call)
        return state, jax.tree_util.tree_map(lambda m: m[-1], metrics)

    step = jax.jit(traces.wrap(fused), donate_argnums=(0,))
    carry = {"state": jax.tree_util.tree_map(jnp.copy, state)}

    def run(i):
        carry["state"], metrics = step(carry["state"], dataset)
        return carry["state"], metrics

    timing = common.measure(run, repeats, warmup, traces)
    pipelined = None
    if FLAGS.pipeline_calls and mesh is None:
        pipelined = common.measure_pipelined(run, FLAGS.pipeline_calls, first=warmup + repeats)
    if FLAGS.trace_dir and mesh is None:
        trace_dir = os.path.join(FLAGS.trace_dir, f"batch{tcfg.batch_size}")
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            jax.block_until_ready(run(0))
    return timing, pipelined


def bench_separate(stack: DecisionStack, tcfg: TrainConfig, dataset: WindowedDataset,
                   state: TrainState, repeats: int, warmup: int) -> dict[str, common.Timing]:
    """{role: timing} of each module's own jitted step; their sum is the sequential baseline
    (each step ends with block_until_ready, as a one-module-at-a-time trainer)."""
    timings = {}
    for role, separate in make_separate_steps(stack, tcfg).items():
        traces = common.TraceCounter()
        step = jax.jit(traces.wrap(separate.__wrapped__))
        carry = {"module": state.modules[role]}
        indices = [jnp.asarray(i, jnp.int32) for i in range(warmup + repeats)]

        def run(i, step=step, carry=carry):
            carry["module"], metrics = step(carry["module"], state.rng, indices[i], dataset)
            return carry["module"], metrics

        timings[role] = common.measure(run, repeats, warmup, traces)
    return timings


def bench_module_parallel(stack: DecisionStack, tcfg: TrainConfig, dataset: WindowedDataset,
                          state: TrainState, repeats: int, warmup: int) -> common.Timing:
    """Timing of one step with each module's state on its own device (`parallelism="modules"`:
    the three module steps dispatched back to back, running concurrently)."""
    place, step = make_module_parallel_step(stack, tcfg)
    carry = {}
    carry["state"], datasets = place(jax.tree_util.tree_map(jnp.copy, state), dataset)

    def run(i):
        carry["state"], metrics = step(carry["state"], datasets)
        return carry["state"], metrics

    return common.measure(run, repeats, warmup)


def step_floor(stack: DecisionStack, tcfg: TrainConfig, dataset: WindowedDataset,
               key: jax.Array, ceilings: dict, dtype: str) -> dict[str, Any]:
    """Floor of one fused step from XLA's cost analysis of the lowered single-step program."""
    one = dataclasses.replace(tcfg, steps=1, log_every=1, checkpoint_every=1, steps_per_call=1)
    state = jax.eval_shape(lambda k: init_train_state(stack, one, k), key)
    costs = common.cost_analysis(jax.jit(make_fused_step(stack, one)), state, dataset,
                                 compile=False)
    _, rate = common.matmul_rate_for(ceilings, dtype)
    state_bytes = common.tree_bytes(state.modules)
    # The whole train state (params, EMA, Adam moments) is read and written once per step.
    floor = common.step_floor_s(costs["flops"], 2 * state_bytes, rate, ceilings["copy_bytes_per_s"])
    return dict(step_flops=costs["flops"], cost_source=costs["source"], state_bytes=state_bytes,
                **floor)


def make_dataset(cfg: StackConfig) -> WindowedDataset:
    episodes = synthetic_episodes(num_episodes=common.option("num_episodes"),
                                  length=common.option("episode_length"), obs_dim=cfg.obs_dim,
                                  act_dim=cfg.act_dim)
    return tiny_dataset(cfg, episodes)


def rows_for_batch(stack: DecisionStack, dataset: WindowedDataset, batch: int, ceilings: dict,
                   state: TrainState, key: jax.Array, record: Callable[[dict], None]) -> dict:
    """One batch size's row, measured fused first; `record(partial_row)` runs after each stage
    (at paper size each stage compiles a U-Net backward pass: a time-limited run keeps what it
    measured)."""
    repeats, warmup = common.option("repeats"), FLAGS.warmup
    steps_per_call = common.option("steps_per_call")
    tcfg = train_config(batch, steps_per_call)
    floor = step_floor(stack, tcfg, dataset, key, ceilings, common.option("train_dtype"))
    t0 = time.perf_counter()
    fused, pipelined = bench_fused(stack, tcfg, dataset, state, repeats, warmup)
    fused_step_s = fused.median_s / steps_per_call
    row = dict(batch=batch, steps_per_call=steps_per_call, fused_ms=1e3 * fused_step_s,
               fused_steps_per_s=1.0 / fused_step_s, floor_ms=1e3 * floor["floor_s"],
               ratio_to_floor=fused_step_s / floor["floor_s"], floor=floor,
               fused_timing=fused.to_dict(), fused_stage_s=time.perf_counter() - t0)
    if pipelined:
        pipelined_step_s = pipelined["per_call_s"] / steps_per_call
        row.update(pipelined_ms=1e3 * pipelined_step_s, pipelined_steps_per_s=1 / pipelined_step_s,
                   pipelined_timing=pipelined)
    record(row)
    if not FLAGS.sequential:
        return row
    t0 = time.perf_counter()
    separate = bench_separate(stack, train_config(batch, 1), dataset, state, repeats, warmup)
    sequential_s = sum(t.median_s for t in separate.values())
    row.update(sequential_ms=1e3 * sequential_s, sequential_steps_per_s=1.0 / sequential_s,
               speedup=sequential_s / fused_step_s, separate_stage_s=time.perf_counter() - t0,
               separate_timing={r: t.to_dict() for r, t in separate.items()})
    for role, timing in separate.items():
        row[f"{role}_ms"] = 1e3 * timing.median_s
    record(row)
    if measures_all_devices():
        multi_device_rows(stack, tcfg, dataset, state, row, repeats, warmup)
        record(row)
    return row


def train_devices() -> list[str]:
    settings = common.str_list(FLAGS.train_devices)
    if not settings or any(s not in ("1", "all") for s in settings):
        raise ValueError(f"--train_devices: expected '1', 'all' or '1,all', got "
                         f"{FLAGS.train_devices!r}")
    return settings


def measures_all_devices() -> bool:
    """--train_devices asks for 'all' and there is more than one device to spread over."""
    return "all" in train_devices() and jax.device_count() > 1


def multi_device_rows(stack: DecisionStack, tcfg: TrainConfig, dataset: WindowedDataset,
                      state: TrainState, row: dict, repeats: int, warmup: int) -> None:
    """Adds the all-device timings to `row`: the fused step data-parallel (needs the batch
    divisible by the device count) and the module-parallel step, with scaling = time on one
    device / time on all (ideal: the device count for data parallelism)."""
    n = jax.device_count()
    row["num_devices"] = n
    steps_per_call = tcfg.steps_per_call
    if tcfg.batch_size % n == 0:
        data, _ = bench_fused(stack, tcfg, dataset, state, repeats, warmup, data_mesh())
        row.update(data_parallel_ms=1e3 * data.median_s / steps_per_call,
                   data_parallel_timing=data.to_dict())
        row["data_parallel_scaling"] = row["fused_ms"] / row["data_parallel_ms"]
        row["data_parallel_efficiency"] = row["data_parallel_scaling"] / n
    else:
        row["data_parallel_skipped"] = f"batch {tcfg.batch_size} not divisible by {n} devices"
    one = dataclasses.replace(tcfg, steps_per_call=1)
    modules = bench_module_parallel(stack, one, dataset, state, repeats, warmup)
    row.update(module_parallel_ms=1e3 * modules.median_s,
               module_parallel_timing=modules.to_dict())
    row["module_parallel_scaling"] = row["fused_ms"] / row["module_parallel_ms"]


def main(argv) -> None:
    precision = common.start_main(argv)
    key = jax.random.PRNGKey(0)
    start = time.perf_counter()
    cfg = common.stack_config(dtype=common.option("train_dtype"), all_modules_dtype=True)
    dataset = make_dataset(cfg)
    print(f"dataset ready after {time.perf_counter() - start:.0f} s", flush=True)
    stack = DecisionStack(cfg, dataset.normalizers)
    # The initial state does not depend on the batch size: initialise (and compile) once.
    state = jax.block_until_ready(init_train_state(stack, train_config(1, 1), key))
    print(f"dataset and initial state ready after {time.perf_counter() - start:.0f} s",
          flush=True)
    with common.exclusive_device(FLAGS.device_lock):
        print(f"device lock held after {time.perf_counter() - start:.0f} s", flush=True)
        measure_all(cfg, dataset, stack, state, key, precision, start)


def measure_all(cfg: StackConfig, dataset: WindowedDataset, stack: DecisionStack,
                state: TrainState, key: jax.Array, precision: str, start: float) -> None:
    """The ceilings, then every batch size's row; prints the tables and writes --out."""
    ceilings = common.measure_ceilings(common.option("matmul_size"), common.option("copy_mb"),
                                       common.option("repeats"))
    print(common.format_ceilings(ceilings), flush=True)
    columns = ["batch", "steps_per_call", "fused_ms", "pipelined_ms", "fused_steps_per_s",
               "observation_ms",
               "reward_ms", "action_ms", "sequential_ms", "speedup", "floor_ms", "ratio_to_floor"]
    if measures_all_devices():
        columns += ["num_devices", "data_parallel_ms", "data_parallel_scaling",
                    "module_parallel_ms", "module_parallel_scaling"]
    rows = []
    # At paper size every batch compiles four U-Net backward passes (fused + three separate):
    # print and record each row as it finishes, so a time-limited run keeps what it measured.
    for batch in common.int_list(common.option("train_batch_sizes"), "train_batch_sizes"):
        def record(row):
            print(f"batch {batch}: {len(row)} fields measured after "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
            write_record(cfg, dataset, precision, ceilings, rows + [row])

        rows.append(rows_for_batch(stack, dataset, batch, ceilings, state, key, record))
        print(common.format_table(rows[-1:], columns), flush=True)
    print("\nTrain step (ms per step; sequential = the three module steps one after another)")
    print(common.format_table(rows, columns))
    timings = [r["fused_timing"] for r in rows] + [
        t for r in rows for t in r.get("separate_timing", {}).values()] + [
        r[k] for r in rows for k in ("data_parallel_timing", "module_parallel_timing") if k in r]
    recompiled = sum(1 for t in timings
                     if t["compiles_after_warmup"] or t["traces_after_warmup"]) + sum(
        1 for r in rows if r.get("pipelined_timing", {}).get("compiles"))
    if recompiled:
        print(f"WARNING: {recompiled} measurement(s) recompiled after warm-up")
    write_record(cfg, dataset, precision, ceilings, rows, recompiled)
    print(f"\nwrote {FLAGS.out}")


def write_record(cfg, dataset, precision, ceilings, rows, recompiled=None) -> None:
    common.write_json(FLAGS.out, "train", common.resolved_options(OPTIONS), {
        "matmul_precision": precision, "ceilings": ceilings,
        "stack_config": dataclasses.asdict(cfg), "dataset_windows": dataset.num_windows,
        "train_devices": FLAGS.train_devices, "device_count": jax.device_count(),
        "rows": rows, "recompiled_after_warmup": recompiled})


if __name__ == "__main__":
    app.run(main)
