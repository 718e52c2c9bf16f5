#!/usr/bin/env bash
# The blocks' attention layouts (models.layers.ATTENTION: "tokens"; "heads", the GPU default since 2026-12-17;
# "reduce") on one GPU:
#   bash benchmarks/gpu_layouts.sh OUTDIR
# 0. benchmarks.hlo_counts at batch 4096: what each layout's scans compile into on this GPU (custom-call
#    targets included, which the profile names only `custom-call`), their optimised HLO kept in $OUT/hlo;
# 1. benchmarks.latency_breakdown: the batch-1 chunk (sampler, with the world inside) in each layout, and the
#    10-evaluation unguided and guided scans at batch 1, 1024 and 4096 (their ratio is section 1's);
# 2. benchmarks.kernel_profile at batch 1: kernels per evaluation, busy and idle device time, per layout;
# (section 1's guided / unguided of both models in the two layouts: benchmarks/gpu_heads.sh, step 1.)
# Each step runs in its own process under a time limit and saves its rows as it measures them. The outputs are
# named *_vs_tokens: the records of 2026-12-17 (tree 3eca011) under the plain names timed plain = tokens.
source "$(dirname "$0")/gpu_steps.sh" "${1:-}"
step hlo_counts_b4096 ${LIMIT_HLO:-60} benchmarks.hlo_counts --batch 4096 --variants plain,_tokens,_reduce \
  --dump "$OUT/hlo" --out "$OUT/hlo_counts_b4096_vs_tokens.json"
step latency_breakdown_layouts ${LIMIT_LATENCY:-250} benchmarks.latency_breakdown --repeats 20 \
  --variant-batches 1,1024,4096 --variants plain,_tokens,_reduce --out "$OUT/latency_breakdown_layouts_vs_tokens.json"
step kernel_profile_layouts ${LIMIT_PROFILE:-110} benchmarks.kernel_profile --kernels xla_tokens,xla_reduce \
  --no-unroll --runs 5 --repeats 50 --out "$OUT/kernel_profile_layouts_vs_tokens.json"
echo "done after $(( $(date +%s) - start )) s"
