#!/usr/bin/env bash
# One device-tool call (< 10 minutes, carry=[".whl"]): env steps/s vs seeds (1 ... 4096) for
# hopper and maze2d-umaze on MJX and on the host's MuJoCo C path, then the closed-loop evaluation
# benchmark at paper size (15 hopper episodes x 1000 steps, replanning every step). JSON and logs
# land in $OUT.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_envs_and_evaluate.sh
set -u
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
OUT=${OUT:-results/bench}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
if ls .whl/*.whl > /dev/null 2>&1; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
        .whl/*.whl > /tmp/pip.log 2>&1 || tail -5 /tmp/pip.log
    export PYTHONPATH="/tmp/site:$PYTHONPATH"
fi
step() {  # step NAME TIMEOUT ARGS...: one benchmark invocation, its log kept in $OUT
    local name=$1 limit=$2; shift 2
    echo "=== $name"
    timeout "$limit" python3 "$@" > "$OUT/$name.log" 2>&1
    echo "exit $?"; grep -v "^\s*$" "$OUT/$name.log" | grep -iv "warn\|warp" | tail -20
}
step bench_envs_gpu 200 benchmarks/bench_envs.py --backends mjx,cpu --envs hopper,maze2d-umaze \
    --num-envs 1,4,16,64,256,1024,4096 --steps 100 --repeats 2 --max-seconds 20 \
    --out "$OUT/bench_envs_gpu.json"
step evaluate_paper "${EVAL_LIMIT:-330}" -m benchmarks.evaluate --preset=paper \
    --eval_samplers=warm20,ddpm:20 --eval_seeds=15,64,256,1024 --sweep_max_steps=20 \
    --out="$OUT/evaluate_paper.json"
ls -la "$OUT"
