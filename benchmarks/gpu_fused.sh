#!/usr/bin/env bash
# The fused Pallas blocks of models.fused against XLA on one GPU (RESULTS.md section 10):
#   bash benchmarks/gpu_fused.sh OUTDIR
# The first run (H200, 2026-12-16, commit 288d986) found them slower than XLA at every batch; this
# command measures what that run left and what says where their time goes:
# 1. one block at batch 64 (benchmarks.fused_blocks: XLA vs the kernels at 4 and 8 warps, one program per
#    sample and row tiles of 16, unguided and forward + pullback; the earlier run stopped inside it);
# 2. the batch-1 scans and chunk with command buffers off, so that each kernel keeps its op name: how long
#    the forward kernel and the pullback kernel each take per launch (benchmarks.kernel_profile --pallas);
# 3. guided / unguided at batch 256, 1024 and 4096, XLA and the kernels in one run
#    (benchmarks.guidance --sections overhead).
# Each program runs in its own process under a time limit (the Pallas programs take 4 to 54 s each to
# compile on an H200) and saves its rows as it measures them, so a stopped step keeps what it measured.
source "$(dirname "$0")/gpu_steps.sh" "${1:-}"
step fused_blocks_b64 150 benchmarks.fused_blocks --batches 64 --warps 4,8 --rows 0,16 \
  --out "$OUT/fused_blocks_b64.json"
XLA_FLAGS="--xla_gpu_enable_command_buffer= ${XLA_FLAGS:-}" \
  step kernel_profile_pallas_no_cmdbuf 190 benchmarks.kernel_profile --pallas --no-unroll --runs 3 --repeats 20 \
  --out "$OUT/kernel_profile_pallas_no_cmdbuf.json"
step bench_guidance_xla_b256 60 benchmarks.guidance --kernels xla --sections overhead --archs joint \
  --batches 256,1024,4096 --out "$OUT/bench_guidance_xla_overhead.json"
step bench_guidance_pallas_b256 150 benchmarks.guidance --kernels pallas --sections overhead --archs joint \
  --batches 256,1024 --out "$OUT/bench_guidance_pallas_overhead_b256.json"
echo "done after $(( $(date +%s) - start )) s"
