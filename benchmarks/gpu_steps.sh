# Sourced by the GPU scripts that run each benchmark in its own process under a time limit
# (gpu_fused.sh, gpu_layouts.sh): `source benchmarks/gpu_steps.sh "$1"` sets OUT (default results/benchmarks/gpu),
# the environment and `start`, and defines `step NAME LIMIT_S MODULE ARGS...`, which runs
# `python3 -m MODULE ARGS...` with its log in $OUT/log_NAME.txt and prints its exit code and seconds.
set -u
OUT=${1:-results/benchmarks/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
start=$(date +%s)
step() {
  local name=$1 limit=$2; shift 2
  local t0=$(date +%s)
  timeout "$limit" python3 -m "$@" > "$OUT/log_$name.txt" 2>&1
  echo "$name: rc $? after $(( $(date +%s) - t0 )) s"
}
