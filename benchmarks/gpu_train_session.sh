#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the fused train step (paper size) of this tree against the
# library of $BASELINE in the same call, 10 steps per call (lax.scan, as the paper configs train
# on GPU).
#   train_baseline:  dstacks_jax/ taken from $BASELINE (e.g. `git archive COMMIT dstacks_jax |
#                    tar x -C ab_baseline`) with this tree's benchmark scripts, batch 32
#   train_new:       this tree at batches $BATCHES (default 32,128,256), a jax.profiler trace of
#                    one call (10 steps) per batch and the optimised HLO of the step (the trace's
#                    kernel names are its fusions)
#   train_flags:     with FLAGS_VARIANT set, this tree at batch 32 again under those extra XLA
#                    flags (e.g. FLAGS_VARIANT="--xla_gpu_enable_command_buffer=" to launch kernels
#                    one by one instead of CUDA graphs: the H200 trace had the GPU idle 2.1 ms per
#                    step inside the 10-step scan)
# Each row is written to the JSON as it finishes, so a time-limited step keeps what it measured.
# (The call of commit 30632c8 ran this script's earlier form: flat vs per-leaf Adam, one step
# per call, then 10.)
# Usage on the GPU machine, from the repository root:
#   BASELINE=ab_baseline bash benchmarks/gpu_train_session.sh
set -u
PRESET=${PRESET:-paper}
BASELINE=${BASELINE:-}
BATCHES=${BATCHES:-32,128,256}
source benchmarks/device_call_setup.sh results/bench
COMMON=(-m benchmarks.train --preset="$PRESET" --repeats=5 --nosequential --steps_per_call=10
        --pipeline_calls=3)
if [[ -n "$BASELINE" ]]; then
    rm -rf /tmp/baseline && mkdir -p /tmp/baseline && cp -r "$BASELINE/dstacks_jax" /tmp/baseline/ \
        && cp -r benchmarks /tmp/baseline/
    (cd /tmp/baseline && PYTHONPATH=/tmp/baseline run_step train_baseline ${BASELINE_LIMIT:-170} \
        "${COMMON[@]}" --train_batch_sizes=32 --out="$OUT/train_baseline.json")
fi
XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=$OUT/hlo --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit_fused" \
    run_step train_new ${NEW_LIMIT:-330} "${COMMON[@]}" --train_batch_sizes="$BATCHES" \
    --trace_dir="$OUT/trace_train" --out="$OUT/train_new.json"
if [[ -n "${FLAGS_VARIANT:-}" ]]; then
    XLA_FLAGS="${XLA_FLAGS:-} $FLAGS_VARIANT" run_step train_flags ${FLAGS_LIMIT:-200} "${COMMON[@]}" \
        --train_batch_sizes=32 --out="$OUT/train_flags.json"
fi
python3 -m benchmarks.trace_summary "$OUT/trace_train/batch32" --steps=10 --top=40 ${TRACE_LINES:-} \
    --out="$OUT/trace_train_new_b32.json" 2>&1 | tail -12
# At most 8 files come back: the JSON records stay, logs and the optimised HLO go in one tar.
(cd "$OUT" && find hlo -name "*after_optimizations.txt" > /tmp/keep 2>/dev/null; \
    tar czf raw.tar.gz *.log $(cat /tmp/keep) 2>/dev/null; rm -rf hlo trace_train *.log)
ls -la "$OUT"
