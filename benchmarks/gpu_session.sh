#!/usr/bin/env bash
# One device-tool call (< 10 minutes) of the paper-size benchmarks; JSON lands in $OUT.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_session.sh
# Each step has its own time limit so that a slow step still leaves the others' results.
set -u
source benchmarks/device_call_setup.sh results/bench
timeout 290 python3 -m benchmarks.sampler --preset=paper --dtypes=float32 \
    --batch_sizes=1,15,256 --samplers=ddpm,ddim20,warm20 --act_samplers=ddpm,warm20 \
    --repeats=3 --out="$OUT/sampler_f32.json" 2>&1 | tee "$OUT/sampler_f32.log" | tail -40
timeout 100 python3 -m benchmarks.sampler --preset=paper --dtypes=bfloat16 \
    --batch_sizes=15,256 --samplers=ddpm --act_samplers= --repeats=3 \
    --out="$OUT/sampler_bf16.json" 2>&1 | tee "$OUT/sampler_bf16.log" | tail -20
timeout 150 python3 -m benchmarks.train --preset=paper --train_batch_sizes=32,256 \
    --repeats=5 --out="$OUT/train.json" 2>&1 | tee "$OUT/train.log" | tail -20
timeout 280 python3 -m benchmarks.evaluate --preset=paper --eval_samplers=ddpm:30,warm20:500 \
    --eval_seeds=1024 --sweep_max_steps=5 --out="$OUT/evaluate.json" 2>&1 | tee "$OUT/evaluate.log" | tail -20
