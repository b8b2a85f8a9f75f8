#!/usr/bin/env bash
# One device-tool call (< 10 minutes) on a machine of several GPUs (issue 7; carry=[".whl"]):
# the fused train step on one GPU vs data-parallel over all and vs one module per GPU, then
# evaluation episodes/s for 1,024 and 4,096 seeds on one GPU vs sharded over all, with scaling.
# JSON (rewritten after every row) and logs land in $OUT.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_multi.sh
# PRESET=tiny WARM=warm3 SEEDS=64,256 (with XLA_FLAGS=--xla_force_host_platform_device_count=4
# on a CPU) smoke-tests it: on a 2-core CPU the default 4,096 seeds overrun the step's 270 s.
set -u
PRESET=${PRESET:-paper}
WARM=${WARM:-warm20}
source benchmarks/device_call_setup.sh results/bench
install_carried_wheels /tmp/pip.log
step train_multi 270 -m benchmarks.train --train_batch_sizes=32,256 --train_devices=1,all \
    --repeats=5
step evaluate_multi 270 -m benchmarks.evaluate --eval_samplers="$WARM:50" --eval_devices=1,all \
    --eval_backend=auto --eval_seeds="${SEEDS:-1024,4096}" --sweep_sampler="$WARM" \
    --sweep_max_steps=20
ls -la "$OUT"
