#!/usr/bin/env bash
# The profile-then-optimise measurements of docs/performance.md on one GPU:
#   bash benchmarks/gpu_perf.sh OUTDIR
# 1. the batch-1 chunk layer by layer (benchmarks.latency_breakdown; with Jacobian
#    reuse too, and the scan variants unrolled / fused at batch 1 and 1024), once with
#    XLA's default command buffers and once with loops and conditionals captured
#    into command buffers too (CUDA graphs: no host round trip per loop test);
# 2. XLA's cost model and measured times of one guided evaluation, plain and
#    with `jax.checkpoint(policy=dots_saveable)` (benchmarks.profile_guidance).
# Each program runs in its own process and writes its JSON as it finishes.
set -u
OUT=${1:-results/benchmarks/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
start=$(date +%s)
python3 -m benchmarks.latency_breakdown --variant-batches 1,1024 --out "$OUT/latency_breakdown.json" > "$OUT/log_latency_breakdown.txt" 2>&1
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
  python3 -m benchmarks.latency_breakdown --out "$OUT/latency_breakdown_cmdbuf.json" \
  > "$OUT/log_latency_breakdown_cmdbuf.txt" 2>&1
python3 -m benchmarks.profile_guidance --batches "${BATCHES:-1,256,1024,4096}" --repeats 20 \
  --out "$OUT/profile.json" > "$OUT/log_profile.txt" 2>&1
echo "done after $(( $(date +%s) - start )) s"
