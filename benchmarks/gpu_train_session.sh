#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the fused train step at batch 32 after Adam moved onto one
# flat vector per module (dstacks_jax/train.py), against the code before it in the same call.
#   train_flat:      this tree, one step per call: blocked calls and 10 pipelined calls (as the
#                    training loop dispatches), a jax.profiler trace of one step, the optimised HLO
#                    (the trace's kernel names are its fusions)
#   train_baseline:  the same with dstacks_jax/ taken from $BASELINE (a tree of the code before,
#                    e.g. `git archive 9d13529 dstacks_jax | tar x -C ab_baseline`), if given
#   train_scan10:    this tree, 10 steps per call (lax.scan, as the paper configs train on GPU)
# Usage on the GPU machine, from the repository root:  BASELINE=ab_baseline bash benchmarks/gpu_train_session.sh
set -u
PRESET=${PRESET:-paper}
BASELINE=${BASELINE:-}
source benchmarks/device_call_setup.sh results/bench
ROOT=$PWD
COMMON=(-m benchmarks.train --preset="$PRESET" --train_batch_sizes=32 --repeats=5 --nosequential)
XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=$OUT/hlo --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit_fused" \
    run_step train_flat 230 "${COMMON[@]}" --trace_dir="$OUT/trace_train" --out="$OUT/train_flat.json"
python3 -m benchmarks.trace_summary "$OUT/trace_train/batch32" --top=30 ${TRACE_LINES:-} \
    --out="$OUT/trace_train_flat_b32.json" 2>&1 | tail -32
if [[ -n "$BASELINE" ]]; then
    # The baseline's library with this tree's benchmark scripts.
    rm -rf /tmp/baseline && mkdir -p /tmp/baseline && cp -r "$BASELINE/dstacks_jax" /tmp/baseline/ \
        && cp -r benchmarks /tmp/baseline/
    (cd /tmp/baseline && PYTHONPATH=/tmp/baseline run_step train_baseline 200 "${COMMON[@]}" \
        --out="$OUT/train_baseline.json")
fi
run_step train_scan10 ${SCAN_LIMIT:-150} "${COMMON[@]}" --steps_per_call=10 --pipeline_calls=3 \
    --out="$OUT/train_scan10.json"
# At most 8 files come back: the JSON records stay, logs and the optimised HLO go in one tar.
(cd "$OUT" && find hlo -name "*after_optimizations.txt" > /tmp/keep 2>/dev/null; \
    tar czf raw.tar.gz *.log $(cat /tmp/keep) 2>/dev/null; rm -rf hlo trace_train *.log)
ls -la "$OUT"
