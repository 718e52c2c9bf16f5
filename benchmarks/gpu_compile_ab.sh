#!/usr/bin/env bash
# The eval program's compile and run time with this tree's fbfm_jax and sim against an older commit's,
# on one machine (README, Performance: compile time of the evaluation program):
#   git archive OLD fbfm_jax sim | tar x -C OLDDIR     (here, before sending the tree to the device)
#   FBFM_OLD_COMMIT=OLD bash benchmarks/gpu_compile_ab.sh OLDDIR OUTDIR
# models, benchmarks and the checkpoints are this tree's; only the two packages the change touched differ.
set -u
OLD=$1; OUT=${2:-results/gpu}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
base=${PYTHONPATH:+$PYTHONPATH:}
A=${CLOSED_LOOP_ARGS:-"--batches 256,4096 --sections throughput,paper_sized"}
for run in ${RUNS:-new1 old1 new2 old2}; do
  case $run in
    new*) path="$base$PWD"; commit=${FBFM_COMMIT:-unknown} ;;
    old*) path="$base$PWD/$OLD:$PWD"; commit=${FBFM_OLD_COMMIT:-old} ;;
  esac
  t0=$(date +%s)
  PYTHONPATH=$path FBFM_COMMIT=$commit timeout ${LIMIT_AB:-150} python3 -m benchmarks.closed_loop $A \
    --out "$OUT/closed_loop_ab_$run.json" > "$OUT/log_closed_loop_ab_$run.txt" 2>&1
  echo "closed_loop_ab_$run: rc $? after $(( $(date +%s) - t0 )) s"
done
