#!/usr/bin/env bash
# The spliced-context action flow against its control at one budget, in one device call:
#   bash benchmarks/gpu_splice.sh OUTDIR END_S [EPISODES]
# On the flat ball_stop stage-wise models FBFM's loss to RTC is the context refresh (eq. state-context-refresh):
# measured slots spliced beside predicted ones, a context the action flow never saw in training. Trained with
# --context-splice 8 on half its windows for 70k steps, the action flow removed most of that cost but lost 22
# points of synchronous success against a model of 125k steps. This call trains, as concurrent processes on the
# one GPU, from scratch and for STEPS each (default 100000, batch 256; the call's time budget may end an arm
# earlier, as its train.json says), on demonstration sets that the call generates first
# (benchmarks.retrain.make_data; ball_stop EPISODES episodes each, default 3000, push PUSH_EPISODES, default 2000):
#   calm0   ball_stop chunks, fork_disturb off, stale_fraction 0
#   obs     calm0 plus half the forks observed windows (observe_fraction 0.5, a kick in half of them)
#   kick05  calm0 with half the forks kicked in their first 8 steps (seed 1; the listen recipe's action-only set)
#   push    push chunks, the shipped push models' first set;  pushk  the same with a quarter of the forks kicked
#   obsc    obs with each observed window's prefix the expert's kick-free plan (--observe-prefix calm)
#   obsc25  obsc with a quarter of the forks observed windows;  pusho  push plus 0.3 of the forks such windows
#   bso / bsk  ball_stop built as pusho / pushk (forks inherit the episode's kick, 30% stale prefixes)
#   sqo / sqk  push_sequence built as pusho / pushk (SEQ_EPISODES episodes each, default 1000)
# the arms of RUNS ("TAG:TASK:DATA:ACTION_ONLY:FLAGS", DATA and ACTION_ONLY variants joined by '+', ACTION_ONLY
# the sets whose windows train the actions only (--action-only-data), FLAGS the extra `fbfm train` flags with ','
# for ' ', `--arch,joint` among them for a joint arm), by default:
#   c0        calm0, the plain objective (the control)
#   c0_f25    calm0, --context-splice 8 --splice-fraction 0.25
#   c0_f50    calm0, --context-splice 8 (a half)
#   sm        obs, --observe-max 8 --state-measured (the state flow reads the measured slots)
#   sm_f25    sm with --context-splice 8 --splice-fraction 0.25
#   sm_f50    sm with --context-splice 8
# (RUNS="p0:push:push+pushk:: L0:ball_stop:calm0:kick05: ..." picks others.) Checkpoints end in
# OUTDIR/ck/TAG.ckpt, training records in OUTDIR/s1/TAG/; the evaluations run elsewhere (`fbfm eval`,
# `fbfm coupling` on the CPU). Without mujoco on the machine: benchmarks/pack_mujoco_site.sh, then
# PYTHONPATH=/tmp/site:$PWD.
set -uo pipefail
T0=$(date +%s); G=${1:?OUTDIR}; END_S=${2:?END_S}; EPISODES=${3:-3000}
STEPS=${STEPS:-100000}; PUSH_EPISODES=${PUSH_EPISODES:-2000}; SEQ_EPISODES=${SEQ_EPISODES:-1000}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 MUJOCO_GL=egl
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
FBFM='import sys; from fbfm_jax.apps.cli import main; sys.exit(main(sys.argv[1:]))'
SPLICE25=--context-splice,8,--splice-fraction,0.25; SPLICE50=--context-splice,8; SM=--observe-max,8,--state-measured
RUNS=${RUNS:-"c0:ball_stop:calm0:: c0_f25:ball_stop:calm0::$SPLICE25 c0_f50:ball_stop:calm0::$SPLICE50
sm:ball_stop:obs::$SM sm_f25:ball_stop:obs::$SM,$SPLICE25 sm_f50:ball_stop:obs::$SM,$SPLICE50"}
# task, episodes, seed, fork kick prob, fork disturb, stale fraction, observe fraction, observe kick prob, prefix
declare -A SPEC=([calm0]="ball_stop $EPISODES 0 0.0 off 0.0 0.0 0.5 stale"
                 [obs]="ball_stop $EPISODES 0 0.0 off 0.0 0.5 0.5 stale"
                 [obsc]="ball_stop $EPISODES 0 0.0 off 0.0 0.5 0.5 calm"
                 [obsc25]="ball_stop $EPISODES 0 0.0 off 0.0 0.25 0.5 calm"
                 [kick05]="ball_stop $EPISODES 1 0.5 off 0.0 0.0 0.5 stale"
                 [push]="push $PUSH_EPISODES 0 0.0 inherit 0.3 0.0 0.5 stale"
                 [pushk]="push $PUSH_EPISODES 0 0.25 inherit 0.3 0.0 0.5 stale"
                 [pusho]="push $PUSH_EPISODES 0 0.0 inherit 0.3 0.3 0.5 calm"
                 [bso]="ball_stop $EPISODES 0 0.0 inherit 0.3 0.3 0.5 calm"
                 [bsk]="ball_stop $EPISODES 0 0.25 inherit 0.3 0.0 0.5 stale"
                 [sqo]="push_sequence $SEQ_EPISODES 0 0.0 inherit 0.3 0.3 0.5 calm"
                 [sqk]="push_sequence $SEQ_EPISODES 0 0.25 inherit 0.3 0.0 0.5 stale")
mkdir -p "$G/ck" "$G/s1"
for v in $(for run in $RUNS; do IFS=: read -r _ _ data only _ <<< "$run"; echo "${data//+/ } ${only//+/ }"; done \
           | tr ' ' '\n' | sort -u); do
  read -r task episodes seed kick disturb stale observe okick prefix <<< "${SPEC[$v]}"
  python -c "
from benchmarks.retrain import make_data; import pathlib, json
r = make_data('$task', pathlib.Path('$G'), $episodes, $seed, 'chunks', min(1000, $episodes), $kick, '$disturb', $stale,
              $observe, $okick, '$prefix')
print(json.dumps(r)); pathlib.Path('$G/$v.latents').write_text(r['latents'])
" > "$G/$v.data.log" 2>&1 &
done
wait
grep -hv Warning "$G"/*.data.log
BUDGET=$(( END_S - ($(date +%s) - T0) - 20 ))
echo "data done at $(( $(date +%s) - T0 )) s; training budget $BUDGET s"
for run in $RUNS; do
  IFS=: read -r tag task data only flags <<< "$run"
  latents() { local v out=""; for v in ${1//+/ }; do out="$out,$(cat "$G/$v.latents")"; done; echo "${out#,}"; }
  extra=(); [ -n "$only" ] && extra=(--action-only-data "$(latents "$only")")
  mkdir -p "$G/s1/$tag"
  # shellcheck disable=SC2086
  python -c "$FBFM" train --task "$task" --arch stagewise --data "$(latents "$data")" --out "$G/s1/$tag" \
    --token-layout flat --width 256 --depth 4 --mlp-ratio 2 --steps "$STEPS" --batch-size 256 --lr 3e-4 \
    --warmup 1000 --time-budget-s "$BUDGET" --steps-per-call 200 --val-every 2000 --no-progress \
    ${flags//,/ } "${extra[@]}" \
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
