#!/usr/bin/env bash
# One device-tool call (< 10 minutes, carry=[".whl"]): the behaviour policies of hopper, walker2d
# and halfcheetah, trained side by side on one GPU (brax SAC on our envs, MuJoCo C physics on the
# host's cores), each stopped at $MAX_SECONDS. Each env's policy directory comes back as one
# uncompressed tar in $OUT (the device tool returns at most 8 files); unpack with
#   tar xf hopper.tar -C results/behaviour
# Usage on the GPU machine, from the repository root:
#   bash experiments/datagen/gpu_behaviour_policies.sh
set -u
# Three processes share the card: none may take JAX's default 75% of its memory.
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.25
MAX_SECONDS=${MAX_SECONDS:-460}
SNAPSHOT_EVERY=${SNAPSHOT_EVERY:-20000}
ENVS=${ENVS:-hopper walker2d halfcheetah}
WORK=$(mktemp -d)
source benchmarks/device_call_setup.sh /tmp/behaviour_out
install_carried_wheels "$WORK/pip.log"
for env in $ENVS; do
    timeout $((MAX_SECONDS + 120)) python3 -m dstacks_jax.datagen.behaviour --env "$env" \
        --out "$WORK/$env" --max_seconds "$MAX_SECONDS" --snapshot_every "$SNAPSHOT_EVERY" \
        > "$WORK/$env.log" 2>&1 &
done
wait
for env in $ENVS; do
    echo "=== $env"
    grep -iv "warn\|warp" "$WORK/$env.log" | tail -8
    [ -d "$WORK/$env" ] && cp "$WORK/$env.log" "$WORK/$env/train.log" \
        && tar cf "$OUT/$env.tar" -C "$WORK" "$env"
    grep -iv "warn\|warp" "$WORK/$env.log" > "$OUT/$env.log"
done
ls -la "$OUT"
