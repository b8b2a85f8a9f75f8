#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the fused train step (paper size) of this tree against the
# library of $BASELINE in the same call, 10 steps per call (lax.scan, as the paper configs train
# on GPU).
#   train_baseline_DIR: dstacks_jax/ taken from each directory DIR of $BASELINE (comma
#                    separated; e.g. `git archive COMMIT dstacks_jax | tar x -C ab_baseline`) with
#                    this tree's benchmark scripts, batch 32
#   train_new:       this tree at batches $BATCHES (default 32,128,256), a jax.profiler trace of
#                    one call (10 steps) per batch and the optimised HLO of the step (the trace's
#                    kernel names are its fusions)
#   train_flags:     with FLAGS_VARIANT and / or VARIANT_ARGS set, this tree at batch 32 again
#                    under those extra XLA flags and benchmark arguments (e.g.
#                    FLAGS_VARIANT="--xla_gpu_enable_command_buffer=" to launch kernels one by one
#                    instead of CUDA graphs; VARIANT_ARGS=--conv_impl=shift for the U-Net's
#                    convolutions without im2col copies)
# Each row is written to the JSON as it finishes, so a time-limited step keeps what it measured;
# LIMIT (default 540 s) bounds every process.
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
        --pipeline_calls=3 --device_lock=/tmp/device.lock)
# All processes start at once: each prepares its dataset and initial state (60-85 s at paper
# size while trees initialised on the GPU; this tree now initialises on the host CPU) while
# another holds the device lock, and times only under it
# (ceilings, compile, measurements), so no two processes ever time at the same moment. Each
# takes an equal share of the GPU memory.
TREES=(${BASELINE//,/ })
PROCESSES=$(( ${#TREES[@]} + 1 ))
VARIANT="${FLAGS_VARIANT:-}${VARIANT_ARGS:-}"
[[ -n "$VARIANT" ]] && PROCESSES=$(( PROCESSES + 1 ))
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $PROCESSES, 3))")
for tree in "${TREES[@]}"; do  # BASELINE=dir1,dir2: each one's row is train_baseline_DIR
    name=$(basename "$tree")
    rm -rf "/tmp/baseline_$name" && mkdir -p "/tmp/baseline_$name" \
        && cp -r "$tree/dstacks_jax" benchmarks "/tmp/baseline_$name/"
    (cd "/tmp/baseline_$name" && PYTHONPATH="/tmp/baseline_$name" run_step "train_baseline_$name" \
        ${LIMIT:-540} "${COMMON[@]}" --train_batch_sizes=32 \
        --out="$OUT/train_baseline_$name.json" > "$OUT/summary_baseline_$name.txt") &
done
# NEW_DELAY seconds later, so that (setups taking about as long) the baselines take the lock first.
sleep "${NEW_DELAY:-0}" && XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=$OUT/hlo --xla_dump_hlo_as_text --xla_dump_hlo_module_re=jit_fused" \
    run_step train_new ${LIMIT:-540} "${COMMON[@]}" --train_batch_sizes="$BATCHES" \
    --trace_dir="$OUT/trace_train" --out="$OUT/train_new.json" > "$OUT/summary_new.txt" &
if [[ -n "$VARIANT" ]]; then
    XLA_FLAGS="${XLA_FLAGS:-} ${FLAGS_VARIANT:-}" run_step train_flags ${LIMIT:-540} "${COMMON[@]}" \
        ${VARIANT_ARGS:-} --train_batch_sizes=32 --out="$OUT/train_flags.json" \
        > "$OUT/summary_flags.txt" &
fi
wait
cat "$OUT"/summary_*.txt && rm -f "$OUT"/summary_*.txt
grep -h "lock held\|ready after\|measured after" "$OUT"/*.log
python3 -m benchmarks.trace_summary "$OUT/trace_train/batch32" --steps=10 --top=40 ${TRACE_LINES:-} \
    --out="$OUT/trace_train_new_b32.json" 2>&1 | tail -12
# At most 8 files come back: the JSON records stay, logs and the optimised HLO go in one tar.
(cd "$OUT" && find hlo -name "*after_optimizations.txt" > /tmp/keep 2>/dev/null; \
    tar czf raw.tar.gz *.log $(cat /tmp/keep) 2>/dev/null; rm -rf hlo trace_train *.log)
ls -la "$OUT"
