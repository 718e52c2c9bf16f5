#!/usr/bin/env bash
# The whole GPU suite on one machine (H100 / H200), one command:
#   bash benchmarks/gpu.sh [OUTDIR] [SECTION ...]      (default: results/gpu, every section in this order)
# Sections:
#   evidence  the paired `fbfm eval` grid (3 tasks x 2 archs x 6 methods), the P_Z screen and kp bisection of
#             `fbfm sweep`, `fbfm predict` and `fbfm mechanism`, as parallel processes (their compiles run on
#             separate CPU cores; the persistent compilation cache shares identical programs)
#   guidance  benchmarks.guidance: guided / unguided per batch, the batch-1 chunk at K in LAT_STEPS (10,4), the
#             reference comparison and bf16 precision (docs/performance.md sections 1 to 6)
#   latency   benchmarks.latency_breakdown: the batch-1 chunk layer by layer, the scan variants at batch 1,
#             1024 and 4096 (fixed attention layouts included), with XLA's default command buffers and with
#             loops and conditionals captured too; benchmarks.profile_guidance: XLA's cost model per evaluation
#   kernels   benchmarks.kernel_profile: kernels per evaluation and the device's busy and idle time, under the
#             default flags, with command buffers off and with cuBLAS for every GEMM; the scans at BIG_BATCH;
#             benchmarks.hlo_counts: what each attention layout compiles into
#   flags     XLA flag sets against the batch-1 latency (one process per set; FLAG_SETS="name|flags;..."
#             replaces the list below); a flag this XLA does not know makes its step fail, its log says so
#   gains     on push and ball_stop x joint and stage-wise (CELLS="task:arch ..." picks): the paper's kp log
#             bisection on seed 1, apart from the evaluation's seed 0 (these three sections, like evidence, run
#             their processes without a time limit of their own: bound them with `timeout`)
#   safeguards  on CELLS: the kp grid 0.01 .. 1000 (2 points per decade) under each safeguard (none,
#             trust_region at rho 1, clip at CLIP), as parallel processes
#   followup  after `gains`, on CELLS: P against PI and PID at each cell's bisected kp (a ki sweep, then a kd
#             sweep at the best ki), and the solver-steps study (num_steps K in STEPS for RTC and FBFM, Euler
#             and AB2, and FBFM with the Jacobian reused every second step)
# Every step runs in its own process under a time limit (LIMIT_SCALE multiplies them) with its log in
# OUTDIR/log_STEP.txt and saves its rows as it measures them, so a stopped step keeps what it measured.
# SIZE=tiny shrinks every step for a dry run on a CPU. Without mujoco on the machine: benchmarks/pack_mujoco_site.sh.
# An image with JAX but not this package's other dependencies needs their py3.12 wheels beside mujoco's, e.g.
#   pip download --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux2014_x86_64 -d .whl \
#     tyro docstring-parser typeguard typing-extensions shtab tqdm matplotlib contourpy cycler fonttools \
#     kiwisolver pillow pyparsing python-dateutil six packaging imageio
# (`fbfm` imports tyro at start: without it every command there fails at once).
# The records are rendered by `python -m benchmarks.report`. The device copy has no .git: pass the commit in,
# FBFM_COMMIT=$(git rev-parse --short HEAD).
set -u
OUT=${1:-results/gpu}
shift || true
SECTIONS=${*:-evidence guidance latency kernels flags}  # gains, safeguards and followup only when named
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=egl
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export FBFM_COMMIT=${FBFM_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}
start=$(date +%s)

if [ "${SIZE:-full}" = tiny ]; then
  EP=4; SW=3; PR=4; MW=8; REP=2; BATCHES=1,8; REFB=8; BIG_BATCH=8; SCALE=${LIMIT_SCALE:-4}
  KPS="0.01 10"; STEPS="2 10"; CELLS=${CELLS:-"push:joint"}; PIDV="0 1"
else
  EP=1000; SW=500; PR=256; MW=512; REP=20; BATCHES=1,64,256,1024,4096; REFB=256; BIG_BATCH=${BIG_BATCH:-4096}
  SCALE=${LIMIT_SCALE:-1}
  KPS="0.01 0.0316 0.1 0.316 1 3.16 10 31.6 100 316 1000"; STEPS="2 3 4 5 6 8 10"; PIDV="0 0.03 0.1 0.3 1"
  CELLS=${CELLS:-"push:joint push:stagewise ball_stop:joint ball_stop:stagewise"}
fi
# Endpoint token-norm bound of the clip safeguard, in model units: the largest token norm of the normalised
# training chunks of push (benchmarks.clip_bound; results/gains/clip_bound.json).
CLIP=${CLIP:-2.7}

# step NAME LIMIT_S MODULE ARGS...: `python3 -m MODULE ARGS...` under a time limit, its exit code and seconds.
step() {
  local name=$1 limit=$(( $2 * SCALE )); shift 2
  local t0=$(date +%s)
  timeout "$limit" python3 -m "$@" > "$OUT/log_$name.txt" 2>&1
  echo "$name: rc $? after $(( $(date +%s) - t0 )) s"
}

evidence() {
  local F="python3 -m fbfm_jax.apps.cli" common="--no-progress --out $OUT" pids=()
  for t in push ball_stop push_sequence; do
    for a in joint stagewise; do
      $F eval --tasks $t --archs $a --methods sync none rtc rtc_exp bid fbfm --episodes $EP \
        --name gpu_eval_${t}_$a $common > "$OUT/log_eval_${t}_$a.txt" 2>&1 &
      pids+=("$!:eval_${t}_$a")
    done
  done
  for t in push ball_stop; do
    ( $F sweep --task $t --param p_z --values 1 rms l1 0.1 10 --episodes $SW --name gpu_sweep_pz_$t $common \
      && $F sweep --task $t --param kp --bisect 4 --episodes $SW --name gpu_sweep_kp_$t $common ) \
      > "$OUT/log_sweep_$t.txt" 2>&1 &
    pids+=("$!:sweep_$t")
  done
  $F predict --episodes $PR --name gpu_predict $common > "$OUT/log_predict.txt" 2>&1 &
  pids+=("$!:predict")
  $F mechanism --task push --windows $MW --name gpu_mechanism $common > "$OUT/log_mechanism.txt" 2>&1 &
  pids+=("$!:mechanism")
  for j in "${pids[@]}"; do wait "${j%%:*}"; echo "${j#*:}: rc $?"; done
}

guidance() {
  step guidance 300 benchmarks.guidance --batches $BATCHES --repeats $REP --reference-batch $REFB \
    --latency-steps "${LAT_STEPS:-10,4}" --out "$OUT/guidance.json"
  step guidance_tokens 100 benchmarks.guidance --attention tokens --sections overhead --batches $BATCHES \
    --repeats $REP --out "$OUT/guidance_tokens.json"
}

latency() {
  step latency_breakdown 250 benchmarks.latency_breakdown --repeats $REP --variant-batches $BATCHES \
    --out "$OUT/latency_breakdown.json"
  XLA_FLAGS="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL ${XLA_FLAGS:-}" \
    step latency_breakdown_cmdbuf 120 benchmarks.latency_breakdown --repeats $REP \
    --out "$OUT/latency_breakdown_cmdbuf.json"
  step profile_guidance 200 benchmarks.profile_guidance --batches $BATCHES --repeats $REP \
    --out "$OUT/profile.json"
}

kernels() {
  step kernel_profile 110 benchmarks.kernel_profile --attention tokens,reduce --out "$OUT/kernel_profile.json"
  XLA_FLAGS="--xla_gpu_enable_command_buffer= ${XLA_FLAGS:-}" \
    step kernel_profile_no_cmdbuf 110 benchmarks.kernel_profile --out "$OUT/kernel_profile_no_cmdbuf.json"
  XLA_FLAGS="--xla_gpu_enable_triton_gemm=false ${XLA_FLAGS:-}" \
    step kernel_profile_cublas 110 benchmarks.kernel_profile --out "$OUT/kernel_profile_cublas.json"
  # Large batch, command buffers off so that kernels keep their op names: where the guided scan's excess over
  # twice the unguided one goes, with the hand-written GELU / softmax derivatives and with JAX's own.
  XLA_FLAGS="--xla_gpu_enable_command_buffer= ${XLA_FLAGS:-}" \
    step kernel_profile_b$BIG_BATCH 150 benchmarks.kernel_profile --batch $BIG_BATCH --no-unroll --autodiff \
    --runs 5 --repeats $REP --out "$OUT/kernel_profile_b$BIG_BATCH.json"
  step hlo_counts_b$BIG_BATCH 60 benchmarks.hlo_counts --batch $BIG_BATCH --variants plain,_tokens,_reduce \
    --dump "$OUT/hlo" --out "$OUT/hlo_counts_b$BIG_BATCH.json"
}

flags() {
  # The batch-1 chunk is latency bound (many short kernels, the device idle for much of the wall time), so the
  # flags tried change how many kernels there are or what a launch costs: command buffers (CUDA graphs) around
  # the solver loop, XLA's loop unrolling, Triton for every GEMM, Triton's block-level and multi-output fusions.
  local cb="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
  local sets=${FLAG_SETS:-"default|;cmdbuf_while|$cb;cmdbuf_while_unroll|$cb --xla_gpu_command_buffer_unroll_loops=true;\
cmdbuf_all|$cb --xla_gpu_command_buffer_unroll_loops=true --xla_gpu_graph_min_graph_size=1 \
--xla_gpu_graph_enable_concurrent_region=true;graph_min1|--xla_gpu_graph_min_graph_size=1;\
xla_unroll|--xla_gpu_enable_while_loop_unrolling=WHILE_LOOP_UNROLLING_FULL_UNROLL;\
triton_any|--xla_gpu_triton_gemm_any=true;block_level|--xla_gpu_experimental_enable_fusion_block_level_rewriter=true;\
multi_output|--xla_gpu_unsupported_enable_triton_multi_output_fusion=true"}
  local entries e name all
  IFS=';' read -ra entries <<< "$sets"
  for e in "${entries[@]}"; do
    name=${e%%|*}
    all=$(echo ${e#*|} ${XLA_FLAGS:-})  # XLA reads a value not starting with "--" as a file name
    XLA_FLAGS="$all" step "flags_$name" 75 benchmarks.latency_breakdown --repeats $REP --variants plain \
      --out "$OUT/latency_breakdown_flags_$name.json"
  done
}

# waitall NAME:PID ...: waits for each background process and prints its exit code.
waitall() {
  local j
  for j in "$@"; do wait "${j#*:}"; echo "${j%%:*}: rc $?"; done
}

gains() {
  local F="python3 -m fbfm_jax.apps.cli" common="--no-progress --out $OUT" pids=() c t a
  for c in $CELLS; do
    t=${c%%:*}; a=${c#*:}
    $F sweep --task $t --arch $a --param kp --bisect 4 --seed 1 --episodes $SW --name kp_bisect_${t}_$a $common \
      > "$OUT/log_kp_bisect_${t}_$a.txt" 2>&1 &
    pids+=("kp_bisect_${t}_$a:$!")
  done
  waitall "${pids[@]}"
}

safeguards() {
  local F="python3 -m fbfm_jax.apps.cli" common="--no-progress --out $OUT" pids=() c t a g
  for c in $CELLS; do
    t=${c%%:*}; a=${c#*:}
    for g in none trust_region clip; do
      $F sweep --task $t --arch $a --param kp --values $KPS --safeguard $g --rho 1 \
        $( [ $g = clip ] && echo --clip $CLIP ) --episodes $SW --name kp_${g}_${t}_$a $common \
        > "$OUT/log_kp_${g}_${t}_$a.txt" 2>&1 &
      pids+=("kp_${g}_${t}_$a:$!")
    done
  done
  waitall "${pids[@]}"
}

# best_value RECORD: the value of a sweep record's best row; ties go to the gain nearest 1 on a log axis (as the
# bisection breaks them) for kp, to the smallest value (P before PI before PID) for ki and kd.
best_value() {
  python3 -c "
import json, math, sys
r = json.load(open(sys.argv[1]))
tie = (lambda v: -abs(math.log(v))) if r['config']['param'] == 'kp' else (lambda v: -v)
print(max(r['rows'], key=lambda x: (x['success'], tie(x['value'])))['value'])" "$1"
}

followup() {
  local F="python3 -m fbfm_jax.apps.cli" common="--no-progress --out $OUT" pids=() c t a kp m s
  for c in $CELLS; do
    t=${c%%:*}; a=${c#*:}
    if kp=$(best_value "$OUT/kp_bisect_${t}_$a.json" 2> /dev/null); then
      ( $F sweep --task $t --arch $a --param ki --values $PIDV --kp $kp --episodes $EP --name pid_ki_${t}_$a $common \
      && $F sweep --task $t --arch $a --param kd --values $PIDV --kp $kp \
           --ki "$(best_value "$OUT/pid_ki_${t}_$a.json")" --episodes $EP --name pid_kd_${t}_$a $common ) \
        > "$OUT/log_pid_${t}_$a.txt" 2>&1 &
      pids+=("pid_${t}_$a:$!")
    else
      echo "pid_${t}_$a: skipped, no bisection record $OUT/kp_bisect_${t}_$a.json (run the gains section first)"
    fi
    for m in rtc fbfm; do
      for s in euler ab2; do
        $F sweep --task $t --arch $a --method $m --solver $s --param num_steps --values $STEPS --episodes $SW \
          --name steps_${m}_${s}_${t}_$a $common > "$OUT/log_steps_${m}_${s}_${t}_$a.txt" 2>&1 &
        pids+=("steps_${m}_${s}_${t}_$a:$!")
      done
    done
    $F sweep --task $t --arch $a --method fbfm --native-every 2 --param num_steps --values $STEPS --episodes $SW \
      --name steps_fbfm_reuse2_${t}_$a $common > "$OUT/log_steps_fbfm_reuse2_${t}_$a.txt" 2>&1 &
    pids+=("steps_fbfm_reuse2_${t}_$a:$!")
  done
  waitall "${pids[@]}"
}

for s in $SECTIONS; do
  case $s in
    evidence|guidance|latency|kernels|flags|gains|safeguards|followup) echo "== $s"; $s ;;
    *) echo "gpu.sh: error: unknown section $s; choose from evidence guidance latency kernels flags gains" \
         "safeguards followup" >&2
       exit 2 ;;
  esac
done
echo "done after $(( $(date +%s) - start )) s"
