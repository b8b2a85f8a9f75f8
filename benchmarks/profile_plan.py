"""Per-kernel GPU times of one observation plan, under Nsight Compute (ncu).

The plan (`--batch_sizes` first entry, `--samplers` first entry, `--dtypes` first entry, the
shared size flags) is compiled and run once as a warm-up, then run once more between
cudaProfilerStart / cudaProfilerStop, so that `ncu --profile-from-start off` sees only the
kernels of that one plan, not the compilation's autotuning. Use a few denoising steps
(`--diffusion_steps`): every step launches the same kernels, and ncu serialises each one.

GPU (device tool), then summarise the CSV by kernel (benchmarks/ncu_summary.py):
  ncu --profile-from-start off --clock-control none --csv --page raw \
      --metrics gpu__time_duration.sum python3 -m benchmarks.profile_plan --preset=paper \
      --diffusion_steps=5 --batch_sizes=15 --samplers=ddpm > $OUT/ncu_plan.csv
  python3 -m benchmarks.ncu_summary $OUT/ncu_plan.csv --steps=5 --out=$OUT/ncu_plan.json
Without ncu (CPU, a test) the profiler calls are skipped and the plan just runs.

--trace_dir=DIR instead records the profiled plan with jax.profiler (CUPTI on a GPU; no ncu
needed) as a Perfetto trace under DIR, summarised by benchmarks/trace_summary.py:
  python3 -m benchmarks.profile_plan --preset=paper --diffusion_steps=5 --batch_sizes=15 \
      --trace_dir=$OUT/trace
  python3 -m benchmarks.trace_summary $OUT/trace --steps=5 --out=$OUT/trace_plan.json
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

import contextlib

import jax
from absl import app, flags

from benchmarks import common, sampler
from dstacks_jax.modules import make_module

FLAGS = flags.FLAGS


def cuda_profiler() -> tuple:
    """(start, stop) calling the CUDA runtime's cudaProfilerStart / Stop (each returns its
    cudaError_t, 0 = success), or no-ops returning 0 where no CUDA runtime library loads."""
    names = ("libcudart.so", "libcudart.so.12", "libcudart.so.13", ctypes.util.find_library("cudart"))
    for name in names:
        if not name:
            continue
        try:
            runtime = ctypes.CDLL(name)
        except OSError:
            continue
        return runtime.cudaProfilerStart, runtime.cudaProfilerStop
    return (lambda: 0), (lambda: 0)


def main(argv) -> None:
    del argv
    common.apply_matmul_precision()
    method = common.str_list(common.option("samplers"))[0]
    dtype = common.str_list(common.option("dtypes"))[0]
    batch = common.int_list(common.option("batch_sizes"), "batch_sizes")[0]
    cfg = common.stack_config(method, dtype)
    module = make_module("observation", cfg)
    key = jax.random.PRNGKey(0)
    params = common.random_params(module.init)
    context = sampler.plan_context(cfg, batch, key, cfg.observation.diffusion.warm_start_steps > 0)
    plan = jax.jit(module.sample)
    jax.block_until_ready(plan(params, context, key))  # compile and warm up, not profiled
    start, stop = ((lambda: 0), (lambda: 0)) if FLAGS.trace_dir else cuda_profiler()
    trace = (jax.profiler.trace(FLAGS.trace_dir, create_perfetto_trace=True) if FLAGS.trace_dir
             else contextlib.nullcontext())
    profiled_key = jax.block_until_ready(jax.random.fold_in(key, 1))
    started = start()
    with trace:
        jax.block_until_ready(plan(params, context, profiled_key))
    stop()
    if started and jax.default_backend() == "gpu":
        print(f"WARNING: cudaProfilerStart returned error {started}: ncu may have profiled "
              f"nothing", file=sys.stderr)
    print(f"profiled one plan: {method}, {dtype}, batch {batch}, "
          f"{cfg.observation.diffusion.num_steps} diffusion steps on "
          f"{common.device_info()['device_kind']}", file=sys.stderr)


if __name__ == "__main__":
    app.run(main)
