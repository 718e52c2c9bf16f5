#!/usr/bin/env bash
# The eval program's compile and run time with this tree's fbfm_jax and sim against an older commit's,
# on one machine (README, Performance: compile time of the evaluation program):
#   git archive OLD fbfm_jax sim | tar x -C OLDDIR     (here, before sending the tree to the device)
#   FBFM_OLD_COMMIT=OLD bash benchmarks/gpu_compile_ab.sh OLDDIR OUTDIR
# models, benchmarks and the checkpoints are this tree's; only the two packages the change touched differ.
# Each run's log names the fbfm_jax it imported.
set -u
OLD=$1; OUT=${2:-results/benchmarks/gpu}; mkdir -p "$OUT"
case $OLD in /*) ;; *) OLD=$PWD/$OLD ;; esac
# the old wiring looks for checkpoints beside its own package
[ -e "$OLD/checkpoints" ] || ln -s "$PWD/checkpoints" "$OLD/checkpoints"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
base=${PYTHONPATH:+$PYTHONPATH:}
A=${CLOSED_LOOP_ARGS:-"--batches 256,4096 --sections throughput,paper_sized"}
for run in ${RUNS:-new1 old1 new2 old2}; do
  case $run in
    new*) path="$base$PWD"; commit=${FBFM_COMMIT:-unknown} ;;
    old*) path="$base$OLD:$PWD"; commit=${FBFM_OLD_COMMIT:-old} ;;
  esac
  t0=$(date +%s)
  # -P: no current directory in front of PYTHONPATH, which would hide the old packages behind this tree's
  ( export PYTHONPATH=$path FBFM_COMMIT=$commit
    python3 -P -c "import fbfm_jax, sim; print('fbfm_jax from', fbfm_jax.__file__, '; sim from', sim.__file__)"
    timeout ${LIMIT_AB:-150} python3 -P -m benchmarks.closed_loop $A --out "$OUT/closed_loop_ab_$run.json"
  ) > "$OUT/log_closed_loop_ab_$run.txt" 2>&1
  echo "closed_loop_ab_$run: rc $? after $(( $(date +%s) - t0 )) s"
done
