#!/usr/bin/env bash
# One device-tool call (< 10 minutes) of the paper-size benchmarks still unmeasured after the
# session of 2026-12-13 (fifth), with the GPU default conv_impl (im2col GEMMs): the plan at batch
# 1 / 15 with the optimised HLO of the batch-1 plan and its kernel census (is the 0.48 ms per
# denoising step kernel count x launch cost?), the same plans with the step embeddings computed
# inside every step as in training (--step_tables=false), per-kernel times of a short plan under
# ncu, the whole stack's act at batch 15, and the fused train step at batch 32. JSON (written after every row), logs, HLO and the ncu CSV land in $OUT (8 files at
# most come back: tar the rest).
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_session.sh
set -u
PRESET=${PRESET:-paper}  # tiny (a CPU smoke test of this script): also WARM=warm3
WARM=${WARM:-warm20}
# SKIP="sampler_act train" (say) leaves those steps out, for a call with less device time left.
SKIP=${SKIP:-}
source benchmarks/device_call_setup.sh results/bench
skipped() { [[ " $SKIP " == *" $1 "* ]]; }
step() {  # step NAME TIMEOUT ARGS...: run_step with this script's preset and $OUT/NAME.json
    skipped "$1" && { echo "=== $1 skipped"; return; }
    run_step "$1" "$2" "${@:3}" --preset="$PRESET" --out="$OUT/$1.json"
}
step sampler_census 110 -m benchmarks.sampler --dtypes=float32 --batch_sizes=1,15 \
    --samplers=ddpm --act_samplers= --repeats=3 --hlo_out="$OUT/plan_batch1.hlo"
step sampler_no_tables 80 -m benchmarks.sampler --dtypes=float32 --batch_sizes=1,15 \
    --samplers=ddpm --act_samplers= --repeats=3 --step_tables=false
# Per-kernel times of one 5-step plan at batch 15 under Nsight Compute (ncu is on the device
# image; --clock-control none leaves the clocks alone), summarised by kernel name.
echo "=== ncu_plan"
NCU=${NCU:-$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2> /dev/null | tail -1)}
skipped ncu_plan && NCU=""
[ -n "$NCU" ] || echo "ncu not found: the per-kernel profile is skipped"
[ -n "$NCU" ] && timeout 100 "$NCU" --profile-from-start off --clock-control none --csv --page raw \
    --metrics gpu__time_duration.sum python3 -m benchmarks.profile_plan --preset="$PRESET" \
    --diffusion_steps=5 --batch_sizes=15 --samplers=ddpm --dtypes=float32 \
    > "$OUT/ncu_plan.csv" 2> "$OUT/ncu_plan.log"
echo "exit $?"; tail -3 "$OUT/ncu_plan.log"
[ -n "$NCU" ] && python3 -m benchmarks.ncu_summary "$OUT/ncu_plan.csv" --steps=5 --top=20 \
    --out="$OUT/ncu_plan.json"
step sampler_act 120 -m benchmarks.sampler --dtypes=float32 --batch_sizes=15 --samplers="$WARM" \
    --act_samplers="$WARM",ddpm --repeats=3
step train 140 -m benchmarks.train --train_batch_sizes=32 --repeats=5
# The device tool returns at most 8 files: the JSON records stay, the rest goes in one tar.
(cd "$OUT" && tar cf raw.tar --exclude=raw.tar --exclude="*.json" --exclude=gpu.txt . \
    && find . -maxdepth 1 -type f ! -name "*.json" ! -name gpu.txt ! -name raw.tar -delete)
ls -la "$OUT"
