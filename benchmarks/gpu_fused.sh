#!/usr/bin/env bash
# The fused Pallas blocks of models.fused against XLA on one GPU (RESULTS.md section 10):
#   bash benchmarks/gpu_fused.sh OUTDIR
# 1. one block, XLA vs the kernels at 4 and 8 Triton warps, one program per sample and row tiles of 16,
#    unguided and forward + pullback (benchmarks.fused_blocks);
# 2. the batch-1 chunk and the scans at 1024 / 4096 with and without the kernels
#    (benchmarks.latency_breakdown --variants plain,_pallas,_pallas_rows16);
# 3. guided / unguided per solver evaluation with the kernels (benchmarks.guidance --kernels pallas);
# 4. the kernels' launch count and device time in the batch-1 scans (benchmarks.kernel_profile --pallas).
# Each program runs in its own process under a time limit and writes its JSON as it finishes,
# so a slow or failing step does not cost the others.
set -u
OUT=${1:-results/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
start=$(date +%s)
step() {  # step NAME LIMIT_S ARGS...: one benchmark, its log beside its JSON
  local name=$1 limit=$2; shift 2
  local t0=$(date +%s)
  timeout "$limit" python3 -m "$@" > "$OUT/log_$name.txt" 2>&1
  echo "$name: rc $? after $(( $(date +%s) - t0 )) s"
}
step fused_blocks 170 benchmarks.fused_blocks --batches 1,64,1024,4096 --warps 4,8 --rows 0,16 \
  --out "$OUT/fused_blocks.json"
step latency_breakdown_pallas 190 benchmarks.latency_breakdown --repeats 20 --variant-batches 1,1024,4096 \
  --variants plain,_pallas,_pallas_rows16 --out "$OUT/latency_breakdown_pallas.json"
step bench_guidance_pallas 110 benchmarks.guidance --kernels pallas --sections latency,overhead \
  --batches 1,256,1024,4096 --out "$OUT/bench_guidance_pallas.json"
step kernel_profile_pallas 80 benchmarks.kernel_profile --pallas --no-unroll --runs 5 --repeats 50 \
  --out "$OUT/kernel_profile_pallas.json"
echo "done after $(( $(date +%s) - start )) s"
