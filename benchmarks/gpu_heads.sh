#!/usr/bin/env bash
# The blocks' attention heads-first (models.layers.ATTENTION "heads"), the GPU default since 2026-12-17,
# against the "tokens" layout it replaced there (`--kernels xla_tokens`). On an H100 (2026-12-17, RESULTS.md
# section 11) heads-first lowered guided / unguided at batch 4096 from 2.29 to 2.10 (joint scans) and 2.25 to
# 2.11 (stage-wise) and made the guided evaluation 5-10% faster; this command checks the change, on one machine:
#   bash benchmarks/gpu_heads.sh OUTDIR        (mujoco importable for step 2: benchmarks/pack_mujoco_site.sh)
# 1. section 1's guided / unguided of both models at 256, 1024 and 4096, default and tokens;
# 2. the same `fbfm eval` (push, joint and stage-wise, NONE and FBFM, 1000 episodes, same seed) in both
#    layouts, so that the episodes pair: success and its change by, for each arch and method,
#    `fbfm compare --a OUT/gpu_layout_push_joint_xla_tokens --b OUT/gpu_layout_push_joint_xla --cell push/joint
#     --method fbfm` (and `--method none`; stagewise likewise).
source "$(dirname "$0")/gpu_steps.sh" "${1:-}"
export MUJOCO_GL=egl
for k in xla xla_tokens; do
  step bench_guidance_$k ${LIMIT_GUIDANCE:-100} benchmarks.guidance --kernels $k --sections overhead \
    --batches 256,1024,4096 --out "$OUT/bench_guidance_layout_$k.json"
done
jobs_=()
for a in joint stagewise; do
  for k in xla xla_tokens; do
    timeout ${LIMIT_EVAL:-200} python3 -m fbfm_jax.apps.cli eval --tasks push --archs $a --methods none fbfm \
      --episodes ${EPISODES:-1000} --kernels $k --name gpu_layout_push_${a}_$k --no-progress --out "$OUT" \
      > "$OUT/log_eval_${a}_$k.txt" 2>&1 &
    jobs_+=("$!:eval_${a}_$k")
  done
done
for j in "${jobs_[@]}"; do wait "${j%%:*}"; echo "${j#*:}: rc $?"; done
echo "done after $(( $(date +%s) - start )) s"
