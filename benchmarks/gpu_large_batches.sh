#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the two large-batch measurements issue 6 still lacked.
#   train_large:  the fused train step at paper size, batches $TRAIN_BATCHES (default 256,1024;
#                 256 is the card's reference for "the largest batch that helps"), 10 steps per
#                 call, as gpu_train_session.sh times it
#   sampler_b256_<conv>: the observation plan (DDPM-200 with guidance, bf16 compute) at batch
#                 256 with the shift convolutions (bf16's default on GPU since the tenth session)
#                 and with im2col GEMMs ("matmul", which measured 212 plans/s there)
# One process per row, one after another; every JSON is written as its rows finish.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_large_batches.sh
# PRESET=tiny TRAIN_BATCHES=4 SAMPLER_BATCH=2 runs it at CPU size (its test).
set -u
PRESET=${PRESET:-paper}
source benchmarks/device_call_setup.sh results/bench
run_step train_large "${TRAIN_LIMIT:-330}" -m benchmarks.train --preset="$PRESET" --repeats=3 \
    --nosequential --steps_per_call=10 --pipeline_calls=3 \
    --train_batch_sizes="${TRAIN_BATCHES:-256,1024}" --out="$OUT/train_large.json"
for conv in shift matmul; do
    run_step "sampler_b256_$conv" "${SAMPLER_LIMIT:-110}" -m benchmarks.sampler \
        --preset="$PRESET" --conv_impl="$conv" --dtypes=bfloat16 \
        --batch_sizes="${SAMPLER_BATCH:-256}" --samplers=ddpm --act_samplers= --repeats=3 \
        --out="$OUT/sampler_b256_$conv.json"
done
# At most 8 files come back: the logs go in one tar beside the JSON records.
(cd "$OUT" && tar czf large_batches_logs.tar.gz *.log && rm -f *.log)
ls -la "$OUT"
