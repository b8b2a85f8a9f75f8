#!/usr/bin/env bash
# One device-tool call (< 10 minutes): issue 6's next measurements after the H100 calls of
# 2026-12-13 (sixth session, results/bench/*_h100.*). Where the time of a denoising step goes:
# per-kernel times and the GPU's idle share of a 5-step plan at batch 1 and 15, from jax.profiler
# traces (ncu crashed there). The plan at batch 1 / 15 with conv_impl="shift" (one GEMM over all
# taps, no im2col copy) against the default "matmul", in the same call. The fused train step at
# batch 32, after its non-finite check became a select, with a trace of one step. JSON (written
# after every row), logs and the traces land in $OUT (8 files at most come back: the rest goes
# in raw.tar).
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_session.sh
set -u
PRESET=${PRESET:-paper}  # tiny (a CPU smoke test of this script): also WARM=warm3
WARM=${WARM:-warm20}
# SKIP="sampler_act train" (say) leaves those steps out, for a call with less device time left.
source benchmarks/device_call_setup.sh results/bench
trace_plan() {  # trace_plan BATCH: a traced 5-step plan and its per-kernel summary
    skipped "trace_plan_b$1" && { echo "=== trace_plan_b$1 skipped"; return; }
    run_step "trace_plan_b$1" 80 -m benchmarks.profile_plan --preset="$PRESET" \
        --diffusion_steps=5 --batch_sizes="$1" --samplers=ddpm --dtypes=float32 \
        --trace_dir="$OUT/trace_b$1"
    python3 -m benchmarks.trace_summary "$OUT/trace_b$1" --steps=5 --top=25 $TRACE_LINES \
        --out="$OUT/trace_plan_b$1.json" 2>&1 | tail -28
}
# A CPU smoke test has no GPU streams: read the host's XLA threads there.
TRACE_LINES=${TRACE_LINES:-}
trace_plan 1
trace_plan 15
for impl in matmul shift; do
    step "sampler_$impl" 75 -m benchmarks.sampler --dtypes=float32 --batch_sizes=1,15 \
        --samplers=ddpm --act_samplers= --repeats=3 --conv_impl="$impl"
done
step train 200 -m benchmarks.train --train_batch_sizes=32 --repeats=3 --trace_dir="$OUT/trace_train"
skipped train || python3 -m benchmarks.trace_summary "$OUT/trace_train/batch32" --top=25 \
    $TRACE_LINES --out="$OUT/trace_train_b32.json" 2>&1 | tail -28
# The device tool returns at most 8 files: the JSON records stay, the rest goes in one tar
# (the traces' Perfetto files only).
(cd "$OUT" && tar cf raw.tar --exclude=raw.tar --exclude="*.json" --exclude=gpu.txt \
    --exclude="*.xplane.pb" --exclude="*.trace.json.gz" . \
    && find . -mindepth 1 -maxdepth 1 ! -name "*.json" ! -name gpu.txt ! -name raw.tar \
        -exec rm -rf {} +)
ls -la "$OUT"
