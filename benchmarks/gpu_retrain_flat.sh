#!/usr/bin/env bash
# The flat push / ball_stop models of results/flat_gpu on one GPU, inside one 10-minute device call:
#   bash benchmarks/gpu_retrain_flat.sh OUTDIR END_S
# First the demonstrations (benchmarks.retrain.make_data: the self-consistent chunks recipe, 2000 episodes
# plain and 2000 with fork kicks at 0.25, per task; resumed when present), then the four models as four
# concurrent `fbfm train` processes on the one GPU (joint width 384, stage-wise width 256, flat layout, depth
# 4, MLP ratio 2, batch 512), each with the time budget left until END_S seconds after the start. Each run
# ends in OUTDIR/s1/TASK_ARCH/ (model.ckpt, train.json with its command and provenance, loss.csv).
# Without mujoco on the machine: benchmarks/pack_mujoco_site.sh, then PYTHONPATH=/tmp/site:$PWD.
set -uo pipefail
T0=$(date +%s); G=${1:?OUTDIR}; END_S=${2:?END_S}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 MUJOCO_GL=egl
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
FBFM='import sys; from fbfm_jax.apps.cli import main; sys.exit(main(sys.argv[1:]))'
mkdir -p "$G"
for task in push ball_stop; do  # one process per task: the two data programs compile side by side
  python -c "
from benchmarks.retrain import make_data; import pathlib, json
for kick in (0.0, 0.25):
    print(json.dumps(make_data('$task', pathlib.Path('$G'), 2000, 0, 'chunks', 1000, kick)))
" > "$G/$task.data.log" 2>&1 &
done
wait
cat "$G"/*.data.log
BUDGET=$(( END_S - ($(date +%s) - T0) ))
echo "data done at $(( $(date +%s) - T0 )) s; training budget $BUDGET s"
for task in push ball_stop; do
  for arch in joint stagewise; do
    width=384; [ "$arch" = stagewise ] && width=256
    run=$G/s1/${task}_$arch
    mkdir -p "$run"
    python -c "$FBFM" train --task "$task" --arch "$arch" \
      --data "$G/${task}_chunks.latents.npz,$G/${task}_chunks_kick0.25.latents.npz" --out "$run" \
      --token-layout flat --width "$width" --depth 4 --mlp-ratio 2 --steps 400000 --batch-size 512 \
      --lr 3e-4 --warmup 1000 --time-budget-s "$BUDGET" --steps-per-call 200 --val-every 2000 --no-progress \
      > "$run/log.txt" 2>&1 &
    sleep 5  # staggered starts: the four compiles do not all contend at once
  done
done
wait
for run in "$G"/s1/*; do tail -n 2 "$run/log.txt"; done
echo "end at $(( $(date +%s) - T0 )) s"
