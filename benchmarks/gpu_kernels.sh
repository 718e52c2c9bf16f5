#!/usr/bin/env bash
# The kernel profile of docs/performance.md section 9 on one GPU:
#   bash benchmarks/gpu_kernels.sh OUTDIR
# benchmarks.kernel_profile (the batch-1 unguided and guided scans, rolled and
# unrolled, and the whole FBFM chunk, traced with jax.profiler) under XLA's
# default flags, with command buffers (CUDA graphs) off, and with every GEMM on
# cuBLAS instead of Triton: how many kernels a chunk launches, how long the device
# computes and how long it idles between them; then the scans at BIG_BATCH (4096).
set -u
OUT=${1:-results/benchmarks/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
start=$(date +%s)
python3 -m benchmarks.kernel_profile --out "$OUT/kernel_profile.json" > "$OUT/log_kernel_profile.txt" 2>&1
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" python3 -m benchmarks.kernel_profile \
  --out "$OUT/kernel_profile_no_cmdbuf.json" > "$OUT/log_kernel_profile_no_cmdbuf.txt" 2>&1
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_triton_gemm=false" python3 -m benchmarks.kernel_profile \
  --out "$OUT/kernel_profile_cublas.json" > "$OUT/log_kernel_profile_cublas.txt" 2>&1
# Large batch (command buffers off, so kernels keep op names): where the guided scan's excess over
# twice the unguided one goes (RESULTS.md section 1's ratio at >= 1024), with the blocks' hand-written
# GELU / softmax derivatives (the default) and with JAX's own (--autodiff).
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" python3 -m benchmarks.kernel_profile \
  --batch "${BIG_BATCH:-4096}" --no-unroll --autodiff --runs 5 --repeats 20 \
  --out "$OUT/kernel_profile_b${BIG_BATCH:-4096}.json" > "$OUT/log_kernel_profile_b${BIG_BATCH:-4096}.txt" 2>&1
echo "done after $(( $(date +%s) - start )) s"
