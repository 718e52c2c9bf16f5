#!/usr/bin/env bash
# The spliced-context action flow at equal steps, in one device call:
#   bash benchmarks/gpu_splice.sh OUTDIR END_S [EPISODES]
# On the flat ball_stop stage-wise models FBFM's loss to RTC is the context refresh (eq. state-context-refresh):
# measured slots spliced beside predicted ones, a context the action flow never saw in training. Trained with
# --context-splice 8 on half its windows for 70k steps, the action flow removed most of that cost but lost 22
# points of synchronous success against a model of 125k steps. This call trains, as concurrent processes on the
# one GPU, from scratch and for the same STEPS each (default 100000, batch 256), on two demonstration sets
# (benchmarks.retrain.make_data, EPISODES episodes each, default 3000):
#   calm0   chunks, fork_disturb off, stale_fraction 0
#   obs     calm0 plus half the forks observed windows (observe_fraction 0.5, a kick in half of them)
# the arms of RUNS ("TAG:VARIANT:FLAGS", FLAGS the extra `fbfm train` flags with ',' for ' '):
#   c0        calm0, the plain objective (the control)
#   c0_f25    calm0, --context-splice 8 --splice-fraction 0.25
#   c0_f50    calm0, --context-splice 8 (a half)
#   sm        obs, --observe-max 8 --state-measured (the state flow reads the measured slots)
#   sm_f25    sm with --context-splice 8 --splice-fraction 0.25
#   sm_f50    sm with --context-splice 8
# Checkpoints end in OUTDIR/ck/TAG.ckpt, training records in OUTDIR/s1/TAG/; the evaluations run elsewhere
# (`fbfm eval`, `fbfm coupling` on the CPU). Without mujoco on the machine: benchmarks/pack_mujoco_site.sh, then
# PYTHONPATH=/tmp/site:$PWD.
set -uo pipefail
T0=$(date +%s); G=${1:?OUTDIR}; END_S=${2:?END_S}; EPISODES=${3:-3000}
STEPS=${STEPS:-100000}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 MUJOCO_GL=egl
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
FBFM='import sys; from fbfm_jax.apps.cli import main; sys.exit(main(sys.argv[1:]))'
RUNS=${RUNS:-"c0:calm0: c0_f25:calm0:--context-splice,8,--splice-fraction,0.25 c0_f50:calm0:--context-splice,8
sm:obs:--observe-max,8,--state-measured sm_f25:obs:--observe-max,8,--state-measured,--context-splice,8,--splice-fraction,0.25
sm_f50:obs:--observe-max,8,--state-measured,--context-splice,8"}
# fork kick prob, fork disturb, stale fraction, observe fraction, observe kick prob
declare -A SPEC=([calm0]="0.0 off 0.0 0.0 0.5" [obs]="0.0 off 0.0 0.5 0.5")
mkdir -p "$G/ck" "$G/s1"
for v in $(for run in $RUNS; do IFS=: read -r _ v _ <<< "$run"; echo "$v"; done | sort -u); do
  read -r kick disturb stale observe okick <<< "${SPEC[$v]}"
  python -c "
from benchmarks.retrain import make_data; import pathlib, json
r = make_data('ball_stop', pathlib.Path('$G'), $EPISODES, 0, 'chunks', min(1000, $EPISODES), $kick, '$disturb', $stale,
              $observe, $okick)
print(json.dumps(r)); pathlib.Path('$G/$v.latents').write_text(r['latents'])
" > "$G/$v.data.log" 2>&1 &
done
wait
grep -hv Warning "$G"/*.data.log
BUDGET=$(( END_S - ($(date +%s) - T0) - 20 ))
echo "data done at $(( $(date +%s) - T0 )) s; training budget $BUDGET s"
for run in $RUNS; do
  IFS=: read -r tag v flags <<< "$run"
  mkdir -p "$G/s1/$tag"
  # shellcheck disable=SC2086
  python -c "$FBFM" train --task ball_stop --arch stagewise --data "$(cat "$G/$v.latents")" --out "$G/s1/$tag" \
    --token-layout flat --width 256 --depth 4 --mlp-ratio 2 --steps "$STEPS" --batch-size 256 --lr 3e-4 \
    --warmup 1000 --time-budget-s "$BUDGET" --steps-per-call 200 --val-every 2000 --no-progress ${flags//,/ } \
    > "$G/s1/$tag/log.txt" 2>&1 &
  sleep 3  # staggered starts: the compiles do not all contend at once
done
wait
for run in $RUNS; do
  tag=${run%%:*}
  echo "$tag: $(tail -n 1 "$G/s1/$tag/log.txt")"
  [ -f "$G/s1/$tag/model.ckpt" ] && cp "$G/s1/$tag/model.ckpt" "$G/ck/$tag.ckpt"
done
echo "end at $(( $(date +%s) - T0 )) s"
