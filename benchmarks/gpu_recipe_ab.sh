#!/usr/bin/env bash
# Which part of the chunk recipe keeps the ball_stop models from succeeding open loop, in one device call:
#   bash benchmarks/gpu_recipe_ab.sh OUTDIR END_S [EPISODES]
# The flat ball_stop models of results/flat_gpu solve 90% of the disturbed episodes when they replan every step
# but 47% (joint) when they execute 8 actions of each chunk, as every method here does. A history-conditioned
# model cannot foresee a kick that lands inside its chunk, so the inherited kicks, the fork kicks and the stale
# prefixes of the recipe are variance it learns to sample. Four demonstration sets (benchmarks.retrain.make_data,
# EPISODES episodes each, default 3000), one flat model per set trained from scratch, all as concurrent processes
# on the one GPU with the same time budget, then each evaluated (sync, NONE, RTC, FBFM, 1000 paired episodes,
# delay 8, disturbed):
#   calm0   chunks, fork_disturb off, stale_fraction 0: a chunk is a deterministic function of its start
#   calm    chunks, fork_disturb off, stale_fraction 0.3
#   calmk   chunks, fork_disturb off, stale_fraction 0.3, fork kicks 0.25 in the first 8 steps (what FBFM observes)
#   traj    the trajectory recipe, kick futures excluded (the recipe of the step-layout checkpoints)
#   obs     calm0 plus half the forks observed windows (sim.data observe_fraction 0.5, a kick in half of them),
#           trained with --observe-max 8: the model is told how many of its states the sampler observes
#   obsk2   obs with a kick in a fifth of the observed windows
# joint models on the first four, stage-wise on calm0 and calmk (RUNS="VARIANT:ARCH ..." picks others;
# "VARIANT:stagewise:X" trains with --later-noise X, the action context's slots past o noised, and tags the run
# VARIANT_lnX). Runs end in OUTDIR/s1/TAG_ARCH/, checkpoints in OUTDIR/ck_TAG/ball_stop_ARCH.ckpt, evaluations
# (EVAL_METHODS, default sync none rtc fbfm) in OUTDIR/eval/ab_TAG.json.
# Without mujoco on the machine: benchmarks/pack_mujoco_site.sh, then PYTHONPATH=/tmp/site:$PWD.
set -uo pipefail
T0=$(date +%s); G=${1:?OUTDIR}; END_S=${2:?END_S}; EPISODES=${3:-3000}
EVAL_S=${EVAL_S:-150}  # left at the end for the evaluations
EVAL_EPISODES=${EVAL_EPISODES:-1000}
EVAL_METHODS=${EVAL_METHODS:-"sync none rtc fbfm"}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 MUJOCO_GL=egl
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
FBFM='import sys; from fbfm_jax.apps.cli import main; sys.exit(main(sys.argv[1:]))'
mkdir -p "$G/eval"
RUNS=${RUNS:-"calm0:joint calm:joint calmk:joint traj:joint calm0:stagewise calmk:stagewise"}
# recipe, fork kick prob, fork disturb, stale fraction, observe fraction, observe kick prob
declare -A SPEC=([calm0]="chunks 0.0 off 0.0 0.0 0.5" [calm]="chunks 0.0 off 0.3 0.0 0.5"
                 [calmk]="chunks 0.25 off 0.3 0.0 0.5" [traj]="trajectory 0.0 inherit 0.3 0.0 0.5"
                 [obs]="chunks 0.0 off 0.0 0.5 0.5" [obsk2]="chunks 0.0 off 0.0 0.5 0.2")
VARIANTS=$(for run in $RUNS; do echo "${run%%:*}"; done | sort -u)
tag_of() {  # VARIANT:ARCH[:LATER_NOISE] -> VARIANT or VARIANT_lnX
  local v arch ln; IFS=: read -r v arch ln <<< "$1"; echo "$v${ln:+_ln$ln}"
}
for v in $VARIANTS; do
  read -r recipe kick disturb stale observe okick <<< "${SPEC[$v]}"
  python -c "
from benchmarks.retrain import make_data; import pathlib, json
r = make_data('ball_stop', pathlib.Path('$G'), $EPISODES, 0, '$recipe', min(1000, $EPISODES), $kick, '$disturb', $stale,
              $observe, $okick)
print(json.dumps(r)); pathlib.Path('$G/$v.latents').write_text(r['latents'])
" > "$G/$v.data.log" 2>&1 &
done
wait
cat "$G"/*.data.log | grep -v Warning
BUDGET=$(( END_S - EVAL_S - ($(date +%s) - T0) ))
echo "data done at $(( $(date +%s) - T0 )) s; training budget $BUDGET s"
for run in $RUNS; do
  IFS=: read -r v arch ln <<< "$run"
  width=384; [ "$arch" = stagewise ] && width=256
  observe=""; [[ "$v" == obs* ]] && observe="--observe-max 8"
  [ -n "$ln" ] && observe="$observe --later-noise $ln"
  dir=$G/s1/$(tag_of "$run")_$arch
  mkdir -p "$dir"
  python -c "$FBFM" train --task ball_stop --arch "$arch" --data "$(cat "$G/$v.latents")" --out "$dir" \
    --token-layout flat --width "$width" --depth 4 --mlp-ratio 2 --steps 400000 --batch-size 512 \
    --lr 3e-4 --warmup 1000 --time-budget-s "$BUDGET" --steps-per-call 200 --val-every 2000 --no-progress $observe \
    > "$dir/log.txt" 2>&1 &
  sleep 3  # staggered starts: the compiles do not all contend at once
done
wait
for dir in "$G"/s1/*; do echo "$dir: $(tail -n 1 "$dir/log.txt")"; done
echo "training done at $(( $(date +%s) - T0 )) s"
for tag in $(for run in $RUNS; do tag_of "$run"; done | sort -u); do
  mkdir -p "$G/ck_$tag"
  archs=""
  for arch in joint stagewise; do
    if [ -f "$G/s1/${tag}_$arch/model.ckpt" ]; then
      cp "$G/s1/${tag}_$arch/model.ckpt" "$G/ck_$tag/ball_stop_$arch.ckpt"; archs="$archs $arch"
    fi
  done
  [ -n "$archs" ] && python -c "$FBFM" eval --checkpoints "$G/ck_$tag" --tasks ball_stop --archs $archs \
    --methods $EVAL_METHODS --episodes "$EVAL_EPISODES" --name "ab_$tag" --no-progress --out "$G/eval" \
    > "$G/eval/ab_$tag.log" 2>&1 &
done
wait
for f in "$G"/eval/*.log; do echo "== $f"; grep "^ball_stop" "$f"; done
echo "end at $(( $(date +%s) - T0 )) s"
