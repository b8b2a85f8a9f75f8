#!/usr/bin/env bash
# One device-tool call (< 10 minutes), run with carry=[".whl"]: the paper-size observation sampler
# with cuDNN convs ("xla") vs im2col GEMMs ("matmul"), then the hopper behaviour policies (brax SAC
# on our env, stopped at 250 s). Outputs in $OUT: sampler_*.json/log, hopper/ (policy files).
# Usage on the GPU machine, from the repository root:
#   bash benchmarks/gpu_call_sampler_and_hopper.sh
set -u
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
OUT=${OUT:-results/bench}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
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
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
    .whl/*.whl > "$OUT/pip.log" 2>&1 || tail -5 "$OUT/pip.log"
PYTHONPATH="/tmp/site:$PYTHONPATH" timeout 320 python3 -m dstacks_jax.datagen.behaviour \
    --env hopper --out "$OUT/hopper" --max_seconds 250 > "$OUT/hopper.log" 2>&1
echo "exit $?"; grep -iv "warn\|warp" "$OUT/hopper.log" | tail -25
