#!/usr/bin/env bash
# One device-tool call (< 10 minutes), run with carry=[".whl"]: the paper-size observation sampler
# with cuDNN convs ("xla") vs im2col GEMMs ("matmul"), then the hopper behaviour policies (brax SAC
# on our env, stopped at 250 s). Outputs in $OUT: sampler_*.json/log, hopper/ (policy files).
# Usage on the GPU machine, from the repository root:
#   bash benchmarks/gpu_call_sampler_and_hopper.sh
set -u
source benchmarks/device_call_setup.sh results/bench
step() {  # step NAME TIMEOUT ARGS...
    local name=$1 limit=$2; shift 2
    echo "=== $name"
    timeout "$limit" python3 "$@" --out="$OUT/$name.json" > "$OUT/$name.log" 2>&1
    echo "exit $?"; grep -v "^\s*$" "$OUT/$name.log" | grep -iv "warn\|warp" | tail -12
}
step sampler_xla_f32 75 -m benchmarks.sampler --preset=paper --conv_impl=xla \
    --dtypes=float32 --batch_sizes=15 --samplers=ddpm --act_samplers= --repeats=3
step sampler_matmul 130 -m benchmarks.sampler --preset=paper --conv_impl=matmul \
    --dtypes=float32,bfloat16 --batch_sizes=1,15,256 --samplers=ddpm --act_samplers= --repeats=3
echo "=== hopper behaviour policies"
install_carried_wheels "$OUT/pip.log"
timeout 320 python3 -m dstacks_jax.datagen.behaviour \
    --env hopper --out "$OUT/hopper" --max_seconds 250 > "$OUT/hopper.log" 2>&1
echo "exit $?"; grep -iv "warn\|warp" "$OUT/hopper.log" | tail -25
