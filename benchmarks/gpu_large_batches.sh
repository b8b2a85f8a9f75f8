#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the measurements issue 6 still lacked.
#   train_large:  the fused train step at paper size, batches $TRAIN_BATCHES (default 1024,256;
#                 256 is the card's reference for "the largest batch that helps"), 10 steps per
#                 call, as gpu_train_session.sh times it
#   sampler_bf16_shift: the observation plan (DDPM-200 with guidance, bf16 compute) with the
#                 shift convolutions (bf16's default on GPU since the tenth session) at batches
#                 $BF16_BATCHES (default 64,256,1024: the batches not yet measured)
#   sampler_bf16_matmul: the same with im2col GEMMs at batch 256 (212 plans/s in session 7)
#   sampler_f32:  float32 (TF32 GEMMs, the default) at batches $F32_BATCHES (default 15,64,1024)
#                 with DDPM-200, DDIM-10 and DDIM-50 (DDIM-20 and warm starts are measured)
#   sampler_f32_no_graphs: float32 DDIM-10 and DDIM-50 at batch 15 with XLA's command buffers
#                 (CUDA graphs) off: whether they are the ~2 ms per plan that does not shrink with
#                 the step count (twelfth session), against sampler_f32's rows of the same call
# One process per row, one after another, the short sampler rows first (a call cut short keeps
# them); every JSON is written as its rows finish.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_large_batches.sh
# PRESET=tiny with small batches runs it at CPU size (its test).
# SKIP="sampler_f32 train_large" (say) leaves those rows out, for a call with less device time.
set -u
PRESET=${PRESET:-paper}
source benchmarks/device_call_setup.sh results/bench
sampler() {  # sampler NAME LIMIT ARGS...: one observation-plan process, no whole-stack rows
    step "$1" "$2" -m benchmarks.sampler --act_samplers= --repeats=3 "${@:3}"
}
sampler sampler_bf16_shift "${SAMPLER_LIMIT:-150}" --conv_impl=shift --dtypes=bfloat16 \
    --batch_sizes="${BF16_BATCHES:-64,256,1024}" --samplers=ddpm
sampler sampler_bf16_matmul "${SAMPLER_LIMIT:-60}" --conv_impl=matmul --dtypes=bfloat16 \
    --batch_sizes="${BF16_MATMUL_BATCHES:-256}" --samplers=ddpm
sampler sampler_f32 "${SAMPLER_LIMIT:-130}" --dtypes=float32 \
    --batch_sizes="${F32_BATCHES:-15,64,1024}" --samplers="${F32_SAMPLERS:-ddpm,ddim10,ddim50}"
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" sampler sampler_f32_no_graphs \
    "${SAMPLER_LIMIT:-60}" --dtypes=float32 --batch_sizes="${NO_GRAPHS_BATCHES:-15}" \
    --samplers="${NO_GRAPHS_SAMPLERS:-ddim10,ddim50}"
step train_large "${TRAIN_LIMIT:-250}" -m benchmarks.train --repeats=3 --nosequential \
    --steps_per_call=10 --pipeline_calls=3 --train_batch_sizes="${TRAIN_BATCHES:-1024,256}"
# At most 8 files come back: the logs go in one tar beside the JSON records.
(cd "$OUT" && tar czf large_batches_logs.tar.gz *.log && rm -f *.log)
ls -la "$OUT"
