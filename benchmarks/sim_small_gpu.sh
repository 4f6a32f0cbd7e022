#!/usr/bin/env bash
# Issue 19's three variants (configs/sim_small_{vanilla,anchor,anchor4d}.py; FAMILY=sim_cpu: configs/sim_cpu_*.py,
# the CPU size, with NO_WHEELS=1 EVAL_SEQUENTIAL=1 and a TRAIN_DEADLINE_S past the run) on one GPU: the shared demonstrations
# collected once, then the three trained side by side on the same card (each a small, launch-bound model that
# leaves most of the card idle alone), then each evaluated (4 tasks x 24 canonical episodes x 3 seeds, as the
# configs' train-end evaluation, with a GIF of a success and a failure per task) and the same on the
# occlusion-stress tasks (eval.py --occlusion target).
#
#   bash benchmarks/sim_small_gpu.sh probe 400           # anchor4d only: 400 steps and 2 episodes/task, to time it
#   bash benchmarks/sim_small_gpu.sh variants 6000       # the three, up to 6000 steps each (the configs' value)
#   EPISODES_PER_TASK=1 NO_WHEELS=1 TRAIN_DEADLINE_S=60 CHECKPOINT_EVERY=2 EVAL_EPISODES=1 EVAL_SEEDS=0 \
#     bash benchmarks/sim_small_gpu.sh variants 1000     # a CPU smoke run (writes a 1-episode demo set!)
#
# variants: training stops at TRAIN_DEADLINE_S seconds after the script's start (default 330) if the three have
# not finished, and all three are evaluated at the same step: the last multiple of CHECKPOINT_EVERY (default 500)
# that every one of them saved (a SIGTERM'd train.py saves its current step and exits). Same steps, same data,
# same seed: the comparison stays one of variants only; the step is in timeline.txt and common_step.txt.
#
# Everything but the checkpoints comes back as $OUT/sim_small.tar.gz (rewritten every 20 s, so an overrun still
# returns the logs): per variant console.log, train.log, summary.json, metrics.jsonl, eval_{none,target}.json /
# .log / .console, videos/, and the timeline. Checkpoints stay on the machine (runs/, which a warm machine keeps
# between calls): at 18M parameters with Adam they exceed what a device call brings back (8 files, 16 MiB each).
set -u
mode=${1:?probe or variants}
steps=${2:?total steps}
family=${FAMILY:-sim_small}  # configs/<family>_{vanilla,anchor,anchor4d}.py (sim_cpu: the CPU size)
export FAMILY=$family
OUT=${OUT:-/tmp/sim_small_out}
WORK=${SIM_SMALL_WORK:-$(mktemp -d /tmp/sim_small.XXXXXX)}
mkdir -p "$OUT" "$WORK"
export PYTHONUNBUFFERED=1
if [ -d .whl ] && [ -z "${NO_WHEELS:-}" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl || exit 1
fi
export PYTHONPATH=$PWD/.site:$PWD:${PYTHONPATH:-}
bundle() { tar czf "$OUT/sim_small.tar.gz.tmp" -C "$WORK" . 2>/dev/null && mv "$OUT/sim_small.tar.gz.tmp" "$OUT/sim_small.tar.gz"; }
(while sleep 20; do bundle; done) & bundler=$!
trap 'kill $bundler 2>/dev/null; bundle' EXIT
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee "$WORK/gpu.txt"
stamp() { echo "=== $1 $(date -u +%H:%M:%S) (+$SECONDS s)" | tee -a "$WORK/timeline.txt"; }

stamp collect
# The demonstrations the three configs share (runs/sim_small/sim_demos): collected and converted once, here.
python3 - > "$WORK/collect.log" 2>&1 <<'PY'
import os
from anchorvla_jax.training import config as config_lib, run
c = config_lib.from_file("configs/" + os.environ.get("FAMILY", "sim_small") + "_anchor4d.py")
if os.environ.get("EPISODES_PER_TASK"):  # a CPU smoke run of this script
    c.data.sim_demos.episodes_per_task = int(os.environ["EPISODES_PER_TASK"])
print(run.prepare_sim_demos(c))
PY
rc=$?; tail -3 "$WORK/collect.log"; stamp "collect rc=$rc"
[ $rc -eq 0 ] || exit $rc
cp "runs/$family/sim_demos/collect_report.json" "$WORK/" 2>/dev/null

train_variant() {  # variant, work directory, extra train flags... (in the background: its pid is $!)
  local v=$1 w=$2; shift 2
  mkdir -p "$WORK/$v"
  python3 train.py --config "configs/${family}_$v.py" --config.train.total_steps="$steps" \
    --config.train.workdir="$w" --config.train.progress_bar=False --config.train.eval_episodes=0 \
    ${EPISODES_PER_TASK:+--config.data.sim_demos.episodes_per_task=$EPISODES_PER_TASK} "$@" > "$WORK/$v/console.log" 2>&1 &
}

collect_variant() {  # variant, work directory: the run's records into the bundle
  for f in summary.json metrics.jsonl train.log; do cp "$2/$f" "$WORK/$1/" 2>/dev/null; done
}

eval_variant() {  # variant, work directory, step, episodes per task, seeds, occlusion
  # The canonical episodes as the train-end evaluation runs them (k = 1, SimplerEnv's step limits, the demos'
  # camera size and backend); on the unoccluded tasks with a GIF of each task's first success and first failure.
  local v=$1 w=$2 step=$3 episodes=$4 seeds=$5 occlusion=$6
  local videos=()
  if [ "$occlusion" = none ]; then videos=(--video-dir "$WORK/$v/videos" --videos outcomes); fi
  python3 eval.py --checkpoint "$w" --step "$step" --episodes "$episodes" --seeds "$seeds" --backend mujoco \
    --execute-steps 1 --occlusion "$occlusion" --label "$v" --no-progress --output "$WORK/$v/eval_$occlusion.json" \
    "${videos[@]}" > "$WORK/$v/eval_$occlusion.console" 2>&1
  echo "$v eval $occlusion step $step rc=$? $(date -u +%H:%M:%S) (+$SECONDS s)" >> "$WORK/timeline.txt"
}

common_step() {  # the last step every variant saved that is a multiple of $1 (or the total $2)
  python3 - "$1" "$2" "$family" <<'PY'
import pathlib, sys
every, total, family = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
def saved(v):
    root = pathlib.Path(f"runs/{family}_{v}/checkpoints")
    steps = [int(p.name) for p in root.iterdir() if p.name.isdigit()] if root.is_dir() else []
    return max([s for s in steps if s % every == 0 or s == total], default=0)
print(min(saved(v) for v in ("vanilla", "anchor", "anchor4d")))
PY
}

case $mode in
  probe)
    stamp probe
    train_variant anchor4d runs/sim_small_probe --config.train.checkpoint_every="$steps"; wait $!
    echo "anchor4d train rc=$? $(date -u +%H:%M:%S) (+$SECONDS s)" >> "$WORK/timeline.txt"
    collect_variant anchor4d runs/sim_small_probe
    for occlusion in none target; do eval_variant anchor4d runs/sim_small_probe "$steps" 2 0 $occlusion; done
    stamp "probe done" ;;
  variants)
    every=${CHECKPOINT_EVERY:-500}
    deadline=${TRAIN_DEADLINE_S:-330}
    stamp "variants: train to step $steps or until +$deadline s"
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.15  # six processes at once at most (the evaluations)
    declare -A pid
    for v in vanilla anchor anchor4d; do
      train_variant "$v" "runs/${family}_$v" --config.train.checkpoint_every="$every" --config.train.keep_checkpoints=100
      pid[$v]=$!
    done
    alive() { for p in "${pid[@]}"; do kill -0 "$p" 2>/dev/null && return 0; done; return 1; }
    while [ $SECONDS -lt "$deadline" ] && alive; do sleep 3; done
    for v in vanilla anchor anchor4d; do
      if kill -0 "${pid[$v]}" 2>/dev/null; then
        kill -TERM "${pid[$v]}"; echo "$v stopped at the deadline (+$SECONDS s)" >> "$WORK/timeline.txt"
      fi
    done
    for v in vanilla anchor anchor4d; do
      wait "${pid[$v]}"; echo "$v train rc=$? $(date -u +%H:%M:%S) (+$SECONDS s)" >> "$WORK/timeline.txt"
      collect_variant "$v" "runs/${family}_$v"
    done
    common=$(common_step "$every" "$steps")
    echo "$common" > "$WORK/common_step.txt"; stamp "evaluating the three at step $common"
    [ "$common" -gt 0 ] || exit 1
    evals=()
    for v in vanilla anchor anchor4d; do
      for occlusion in none target; do
        if [ -n "${EVAL_SEQUENTIAL:-}" ]; then  # a CPU host: one evaluation at a time (memory)
          eval_variant "$v" "runs/${family}_$v" "$common" "${EVAL_EPISODES:-24}" "${EVAL_SEEDS:-0,1,2}" $occlusion
        else
          eval_variant "$v" "runs/${family}_$v" "$common" "${EVAL_EPISODES:-24}" "${EVAL_SEEDS:-0,1,2}" $occlusion &
          evals+=($!)
        fi
      done
    done
    [ ${#evals[@]} -eq 0 ] || wait "${evals[@]}"
    stamp "variants done" ;;
  *) echo "unknown mode $mode"; exit 2 ;;
esac
for f in "$WORK"/timeline.txt "$WORK"/*/eval_none.console; do echo "--- $f"; grep -v "^\s*$" "$f" | tail -14; done
