#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the observation sampler at paper size with the U-Net's
# convolutions as cuDNN convs ("xla") vs im2col GEMMs ("matmul"), float32 (JAX default precision)
# and bfloat16, XLA's CUDA graphs over the whole sampling loop, plus the fused train step. JSON and logs land in $OUT.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_sampler_variants.sh
# PRESET=tiny runs the same steps at CPU size (a smoke test of this script).
set -u
PRESET=${PRESET:-paper}  # tiny: also FAST=ddpm,ddim5,warm3 FAST_ACT=ddpm,warm3
source benchmarks/device_call_setup.sh results/bench
step sampler_xla_f32 90 -m benchmarks.sampler --conv_impl=xla --dtypes=float32 \
    --batch_sizes=1,15 --samplers=ddpm --act_samplers= --repeats=3
step sampler_matmul_f32 170 -m benchmarks.sampler --conv_impl=matmul --dtypes=float32 \
    --batch_sizes=1,15,256 --samplers="${FAST:-ddpm,ddim20,warm20}" \
    --act_samplers="${FAST_ACT:-ddpm,warm20}" --repeats=3
# XLA's CUDA graphs (command buffers) widened to the while loop of the 200 denoising steps and to
# the GEMMs / cuDNN calls: at batch 1 the plan is launch-bound (~1 ms per U-Net call).
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
    step sampler_matmul_f32_graphs 90 -m benchmarks.sampler --conv_impl=matmul \
    --dtypes=float32 --batch_sizes=1,15 --samplers=ddpm --act_samplers= --repeats=3
step sampler_matmul_bf16 90 -m benchmarks.sampler --conv_impl=matmul --dtypes=bfloat16 \
    --batch_sizes=1,15,256 --samplers=ddpm --act_samplers= --repeats=3
step train_matmul 150 -m benchmarks.train --conv_impl=matmul --train_batch_sizes=32,256 \
    --repeats=5
