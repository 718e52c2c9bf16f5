#!/usr/bin/env bash
# The GPU evidence of the README, in one command on one machine (H100/H200):
#   bash benchmarks/gpu_evidence.sh OUTDIR
# Runs the paired evaluation, the P_Z screen and kp bisection, the prediction
# ablation and the mechanism analysis as parallel processes (their compiles run
# on separate CPU cores; the persistent compilation cache shares identical
# programs), then the guidance benchmarks alone on the GPU. SIZE=tiny shrinks
# everything for a CPU dry run.
set -u
OUT=${1:-results}
mkdir -p "$OUT" "$OUT/bench"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=egl
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/fbfm_jax_cache}
# The device copy has no .git: pass the commit in, e.g. FBFM_COMMIT=$(git rev-parse --short HEAD).
export FBFM_COMMIT=${FBFM_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}
F="python3 -m fbfm_jax.apps.cli"
if [ "${SIZE:-full}" = tiny ]; then EP=4; SW=3; PR=4; MW=8; BENCH="--batches 1,8 --repeats 2 --reference-batch 8"
else EP=1000; SW=500; PR=256; MW=512; BENCH="--batches 1,64,256,1024,4096 --repeats 10 --reference-batch 256"; fi
COMMON="--no-progress --out $OUT"
start=$(date +%s)
for t in push ball_stop push_sequence; do
  for a in joint stagewise; do
    $F eval --tasks $t --archs $a --methods sync none rtc rtc_exp bid fbfm --episodes $EP --name gpu_eval_${t}_$a $COMMON \
      > "$OUT/log_eval_${t}_$a.txt" 2>&1 &
  done
done
for t in push ball_stop; do
  ( $F sweep --task $t --param p_z --values 1 rms l1 0.1 10 --episodes $SW --name gpu_sweep_pz_$t $COMMON \
    && $F sweep --task $t --param kp --bisect 4 --episodes $SW --name gpu_sweep_kp_$t $COMMON ) > "$OUT/log_sweep_$t.txt" 2>&1 &
done
$F predict --episodes $PR --name gpu_predict $COMMON > "$OUT/log_predict.txt" 2>&1 &
$F mechanism --task push --windows $MW --name gpu_mechanism $COMMON > "$OUT/log_mechanism.txt" 2>&1 &
wait
echo "evaluations done after $(( $(date +%s) - start )) s"
left=$(( ${BUDGET_S:-540} - ($(date +%s) - start) ))
if [ "$left" -gt 60 ]; then
  timeout $(( left - 20 )) python3 -m benchmarks.guidance $BENCH --out "$OUT/bench/guidance.json" > "$OUT/log_bench.txt" 2>&1
fi
echo "all done after $(( $(date +%s) - start )) s"
