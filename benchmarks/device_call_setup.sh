# Sourced, from the repository root, by every one-call GPU script (benchmarks/gpu_*.sh,
# experiments/datagen/gpu_behaviour_policies.sh):
#   source benchmarks/device_call_setup.sh DEFAULT_OUT
# puts the repository on PYTHONPATH, makes $OUT (DEFAULT_OUT unless OUT is set) and records the
# card in $OUT/gpu.txt. `install_carried_wheels LOG` installs the wheels carried in .whl/ (the
# device machine has no package index) into /tmp/site and puts them on PYTHONPATH.
# `run_step NAME TIMEOUT ARGS...` runs one `python3 ARGS` under a time limit (XLA_FLAGS trimmed).
# `step NAME TIMEOUT ARGS...` is run_step with `--preset=$PRESET --out=$OUT/NAME.json` added,
# skipped when NAME is a word of $SKIP (`skipped NAME` tests that).
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
OUT=${OUT:-$1}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"

install_carried_wheels() {  # install_carried_wheels LOG: a no-op without .whl/*.whl
    ls .whl/*.whl > /dev/null 2>&1 || return 0
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
        .whl/*.whl > "$1" 2>&1 || tail -5 "$1"
    export PYTHONPATH="/tmp/site:$PYTHONPATH"
}

run_step() {  # run_step NAME TIMEOUT ARGS...: its log in $OUT/NAME.log; prints exit and log tail
    local name=$1 limit=$2; shift 2
    echo "=== $name"
    # Trimmed: XLA reads a value that does not start with "--" (a lone space) as a flags file.
    local xla_flags; read -r xla_flags <<< "${XLA_FLAGS:-}"
    XLA_FLAGS="$xla_flags" timeout "$limit" python3 "$@" > "$OUT/$name.log" 2>&1
    echo "exit $?"; grep -v "^\s*$" "$OUT/$name.log" | grep -iv "warn\|warp\|libtpu" | tail -20
}

skipped() { [[ " ${SKIP:-} " == *" $1 "* ]]; }  # skipped NAME: is NAME a word of $SKIP?

step() {  # step NAME TIMEOUT ARGS...: run_step with the script's $PRESET and $OUT/NAME.json
    skipped "$1" && { echo "=== $1 skipped"; return; }
    run_step "$1" "$2" "${@:3}" --preset="$PRESET" --out="$OUT/$1.json"
}
