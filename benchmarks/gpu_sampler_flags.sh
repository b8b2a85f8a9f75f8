#!/usr/bin/env bash
# One device-tool call (< 10 minutes): the observation plan at paper size (DDPM-200 with
# guidance, batches $BATCHES) under several sets of extra XLA flags, one process each, the
# reference (no extra flags) first, so every row is compared on the same card in the same call.
# The plan's glue around its GEMMs (bias adds, im2col concatenations, GroupNorm statistics) is
# ~half its kernel time (SUMMARY, eighth session); these flags ask XLA to fuse more of it into
# the GEMMs (cuBLASLt epilogues, Triton GEMM fusions for every dot), each also with the
# shift convolutions.
# A flag that this XLA does not know fails only its own step.
# Usage on the GPU machine, from the repository root:  bash benchmarks/gpu_sampler_flags.sh
# PRESET=tiny runs it at CPU size (its test).
set -u
PRESET=${PRESET:-paper}
BATCHES=${BATCHES:-1,15}
LIMIT=${LIMIT:-100}
source benchmarks/device_call_setup.sh results/bench
# name|extra XLA flags|convolution form (nets/conv.py: "matmul" im2col GEMMs, "shift" one GEMM
# over all taps then a shifted sum, whose input a Triton GEMM fusion can read without a copy)
VARIANTS=(
    "reference||matmul"
    "cublaslt|--xla_gpu_enable_cublaslt=true|matmul"
    "triton_any|--xla_gpu_triton_gemm_any=true|matmul"
    "shift||shift"
    "triton_any_shift|--xla_gpu_triton_gemm_any=true|shift"
)
for dtype in ${DTYPES:-float32}; do
    for variant in "${VARIANTS[@]}"; do
        IFS="|" read -r label flags conv <<< "$variant"
        name="sampler_flags_${label}_$dtype"
        XLA_FLAGS="${XLA_FLAGS:-} $flags" run_step "$name" "$LIMIT" -m benchmarks.sampler \
            --preset="$PRESET" --conv_impl="$conv" --dtypes="$dtype" --batch_sizes="$BATCHES" \
            --samplers=ddpm --act_samplers= --repeats=3 --out="$OUT/$name.json"
    done
done
# One line per row, then (at most 8 files come back) every JSON record and log in one tar.
python3 - "$OUT" <<'PY'
import glob, json, os, sys
for path in sorted(glob.glob(os.path.join(sys.argv[1], "sampler_flags_*.json"))):
    for row in json.load(open(path))["plans"]:
        print(f"{os.path.basename(path)[:-5]:45s} batch {row['batch']:4d} "
              f"{row['latency_ms']:9.2f} ms  compile {row['timing']['compile_s']:6.1f} s")
PY
(cd "$OUT" && tar czf sampler_flags.tar.gz sampler_flags_*.json *.log && rm -f sampler_flags_*.json *.log)
ls -la "$OUT"
