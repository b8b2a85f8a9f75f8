#!/usr/bin/env bash
# Trains the behaviour policies of several locomotion envs side by side on one machine (brax SAC
# on our envs; on a GPU the learner runs there and the MuJoCo C physics on the host's cores),
# each stopped after MAX_SECONDS, into OUT_DIR/<env>/ with its training log as train.log.
#
#   bash experiments/datagen/behaviour_policies.sh                       # all three, 400 s each
#   OUT_DIR=/tmp/policies ENVS="hopper walker2d" MAX_SECONDS=1800 bash experiments/datagen/behaviour_policies.sh
#
# One env alone is the plain command:
#   python -m dstacks_jax.datagen.behaviour --env hopper --out results/behaviour/hopper --max_seconds 400
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT_DIR=${OUT_DIR:-results/behaviour}
MAX_SECONDS=${MAX_SECONDS:-400}
SNAPSHOT_EVERY=${SNAPSHOT_EVERY:-20000}
ENVS=${ENVS:-hopper walker2d halfcheetah}
# Several processes share one accelerator: none may take JAX's default 75% of its memory.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.25}
pids=()
for env in $ENVS; do
    mkdir -p "$OUT_DIR/$env"
    python -m dstacks_jax.datagen.behaviour --env "$env" --out "$OUT_DIR/$env" \
        --max_seconds "$MAX_SECONDS" --snapshot_every "$SNAPSHOT_EVERY" \
        > "$OUT_DIR/$env/train.log" 2>&1 &
    pids+=($!)
done
status=0
for pid in "${pids[@]}"; do
    wait "$pid" || status=1
done
for env in $ENVS; do
    echo "=== $env"
    tail -4 "$OUT_DIR/$env/train.log"
done
exit $status
