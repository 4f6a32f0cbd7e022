#!/usr/bin/env bash
# Issue 19's three variants (configs/sim_small_{vanilla,anchor,anchor4d}.py) on one GPU: the shared demonstrations
# collected once, then the three trained side by side on the same card (each a small, launch-bound model that
# leaves most of the card idle alone), each followed by its evaluation (4 tasks x 24 canonical episodes x 3 seeds,
# as the configs' train-end evaluation, with a GIF of a success and a failure per task), then the same on the
# occlusion-stress tasks (eval.py --occlusion target).
#
#   bash benchmarks/sim_small_gpu.sh probe 400           # anchor4d only: 400 steps and 2 episodes/task, to time it
#   bash benchmarks/sim_small_gpu.sh variants 6000       # the three, 6000 steps each (the configs' value)
#   EXPORT=1 bash benchmarks/sim_small_gpu.sh variants N # ... and each run exported (bfloat16) into runs/exports/
#   bash benchmarks/sim_small_gpu.sh fetch anchor4d      # one export into $OUT, in pieces under 16 MiB
#   EPISODES_PER_TASK=1 NO_WHEELS=1 bash benchmarks/sim_small_gpu.sh probe 2   # a CPU smoke run (a new demo set!)
#
# Everything but the checkpoints comes back as $OUT/sim_small.tar.gz (rewritten every 20 s, so an overrun still
# returns the logs): per variant console.log, train.log, summary.json, metrics.jsonl, eval_{none,target}.json, .log and
# .console, videos/, and the timeline. Checkpoints stay on the machine (runs/, which a warm machine keeps between calls): at 18M parameters
# with Adam they exceed what a device call brings back (8 files of at most 16 MiB).
set -u
mode=${1:?probe, variants or fetch}
arg=${2:?total steps, or the variant to fetch}
OUT=${OUT:-/tmp/sim_small_out}
WORK=${SIM_SMALL_WORK:-$(mktemp -d /tmp/sim_small.XXXXXX)}
mkdir -p "$OUT" "$WORK"
export PYTHONUNBUFFERED=1
if [ "$mode" = fetch ]; then  # the export of a variant, split into pieces ($OUT: at most 8 files of 16 MiB)
  d=runs/exports/sim_small_$arg
  tar cf - -C runs/exports "sim_small_$arg" | split -b 15m - "$OUT/sim_small_$arg.tar.part-"
  ls -l "$OUT"; sha256sum "$d/params.safetensors"
  exit 0
fi
if [ -d .whl ] && [ -z "${NO_WHEELS:-}" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl || exit 1
fi
export PYTHONPATH=$PWD/.site:$PWD:${PYTHONPATH:-}
steps=$arg
bundle() { tar czf "$OUT/sim_small.tar.gz.tmp" -C "$WORK" . 2>/dev/null && mv "$OUT/sim_small.tar.gz.tmp" "$OUT/sim_small.tar.gz"; }
(while sleep 20; do bundle; done) & bundler=$!
trap 'kill $bundler 2>/dev/null; bundle' EXIT
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee "$WORK/gpu.txt"
stamp() { echo "=== $1 $(date -u +%H:%M:%S) (+$SECONDS s)" | tee -a "$WORK/timeline.txt"; }

stamp collect
# The demonstrations the three configs share (runs/sim_small/sim_demos): collected and converted once, here.
python3 - > "$WORK/collect.log" 2>&1 <<'EOF'
import os
from anchorvla_jax.training import config as config_lib, run
c = config_lib.from_file("configs/sim_small_anchor4d.py")
if os.environ.get("EPISODES_PER_TASK"):  # a CPU smoke run of this script
    c.data.sim_demos.episodes_per_task = int(os.environ["EPISODES_PER_TASK"])
print(run.prepare_sim_demos(c))
EOF
rc=$?; tail -3 "$WORK/collect.log"; stamp "collect rc=$rc"
[ $rc -eq 0 ] || exit $rc
cp runs/sim_small/sim_demos/collect_report.json "$WORK/" 2>/dev/null

run_variant() {  # variant, work directory, episodes per task, seeds, extra train flags...
  local v=$1 w=$2 episodes=$3 seeds=$4; shift 4
  mkdir -p "$WORK/$v"
  python3 train.py --config "configs/sim_small_$v.py" --config.train.total_steps="$steps" \
    --config.train.workdir="$w" --config.train.progress_bar=False --config.train.eval_episodes=0 \
    ${EPISODES_PER_TASK:+--config.data.sim_demos.episodes_per_task=$EPISODES_PER_TASK} "$@" > "$WORK/$v/console.log" 2>&1
  local rc=$?
  echo "$v train rc=$rc $(date -u +%H:%M:%S) (+$SECONDS s)" >> "$WORK/timeline.txt"
  for f in summary.json metrics.jsonl train.log; do cp "$w/$f" "$WORK/$v/" 2>/dev/null; done
  [ $rc -eq 0 ] || return $rc
  # The canonical episodes as the train-end evaluation runs them (k = 1, SimplerEnv's step limits, the demos'
  # camera size and backend), with a GIF of each task's first success and first failure; then the same on the
  # occlusion-stress tasks.
  for occlusion in none target; do
    python3 eval.py --checkpoint "$w" --episodes "$episodes" --seeds "$seeds" --backend mujoco --execute-steps 1 \
      --occlusion $occlusion --label "$v" --no-progress --output "$WORK/$v/eval_$occlusion.json" \
      $([ $occlusion = none ] && echo "--video-dir $WORK/$v/videos --videos outcomes") > "$WORK/$v/eval_$occlusion.console" 2>&1
    echo "$v eval $occlusion rc=$? $(date -u +%H:%M:%S) (+$SECONDS s)" >> "$WORK/timeline.txt"
  done
  if [ -n "${EXPORT:-}" ]; then
    rm -rf "runs/exports/sim_small_$v"
    python3 -m anchorvla_jax.inference.export --checkpoint "$w" --dtype bfloat16 \
      --out "runs/exports/sim_small_$v" > "$WORK/$v/export.log" 2>&1
  fi
}

case $mode in
  probe)
    stamp probe
    run_variant anchor4d runs/sim_small_probe 2 0 --config.train.checkpoint_every="$steps"
    stamp "probe done" ;;
  variants)
    stamp variants
    # A third of the card's memory each (the default preallocation would give the first process 75%).
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.3
    pids=()
    for v in vanilla anchor anchor4d; do run_variant "$v" "runs/sim_small_$v" 24 0,1,2 & pids+=($!); done
    for p in "${pids[@]}"; do wait "$p"; done
    stamp "variants done" ;;
  *) echo "unknown mode $mode"; exit 2 ;;
esac
for f in "$WORK"/*/console.log; do echo "--- $f"; grep -v "^\s*$" "$f" | tail -25; done
