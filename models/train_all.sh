#!/usr/bin/env bash
# (Re)trains the six shipped agent checkpoints (push, ball_stop, push_sequence x
# joint, stage-wise) as parallel processes on one machine, each within a wall-time
# budget, and copies each run's checkpoint, record and loss curve to OUTDIR:
#   bash models/train_all.sh OUTDIR
# Environment: LATENTS (directory of <task>.latents.npz from `python -m
# models.dataset`, default .gpu), INIT (directory of <task>_<arch>.ckpt to warm
# start from, default checkpoints; empty = from scratch), BUDGET_S (per-process
# wall-time budget, default 480), STEPS (planned steps; the budget shortens the
# schedule, never lengthens it), BATCH (default 1024), TASKS, ARCHS, EXTRA (a
# suffix: also train on $LATENTS/<task>$EXTRA.latents.npz, e.g. EXTRA=_clean for
# noise-free demonstrations), TAG (suffix of the run and output names) and FLAGS
# (more `fbfm train` flags for every run, e.g. "--condition-map goal_queue --lr 1e-4").
# Warm starts keep the checkpoint's normalisation; the optimiser state, warm-up
# and cosine schedule start afresh.
set -u
OUT=${1:-runs/train_all}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
LATENTS=${LATENTS:-.gpu}
INIT=${INIT-checkpoints}
start=$(date +%s)
names=()
for t in ${TASKS:-push ball_stop push_sequence}; do
  for a in ${ARCHS:-joint stagewise}; do
    init=()
    [ -n "$INIT" ] && init=(--init "$INIT/${t}_$a.ckpt")
    data="$LATENTS/$t.latents.npz"
    [ -n "${EXTRA:-}" ] && data="$data,$LATENTS/$t$EXTRA.latents.npz"
    name="${t}_$a${TAG:-}"
    names+=("$name")
    python3 -m fbfm_jax.apps.cli train --task "$t" --arch "$a" --steps "${STEPS:-100000}" \
      --batch-size "${BATCH:-1024}" --data "$data" "${init[@]}" \
      --time-budget-s "${BUDGET_S:-480}" --steps-per-call 100 --val-every 1000 --no-progress \
      --out "runs/train_all_$name" ${FLAGS:-} > "$OUT/log_train_$name.txt" 2>&1 &
  done
done
wait
for name in "${names[@]}"; do  # only this invocation's runs: several may share runs/
  d=runs/train_all_$name
  [ -f "$d/model.ckpt" ] || { echo "no checkpoint from $name (see $OUT/log_train_$name.txt)"; continue; }
  cp "$d/model.ckpt" "$OUT/$name.ckpt"
  cp "$d/train.json" "$OUT/${name}_train.json"
  cp "$d/loss.csv" "$OUT/${name}_loss.csv"
  cp "$d/loss.png" "$OUT/${name}_loss.png"
done
echo "training done after $(( $(date +%s) - start )) s"
