#!/usr/bin/env bash
# One device-machine call that runs several GPU benchmarks in turn, each under its own time limit, so
# that one failing or overrunning stage still leaves the others' figures. Logs and JSON land in $OUT.
#
#   bash benchmarks/gpu_session.sh check:40 qwen:300 policy:250
#   bash benchmarks/gpu_session.sh sim:200 eval:380
#   bash benchmarks/gpu_session.sh train:560
#   POLICY_VARIANTS=anchor4d,anchor4d:unscanned POLICY_ARGS="--breakdown --cached" bash benchmarks/gpu_session.sh policy:200
#   GRAPH_VARIANTS=anchor4d GRAPH_ARGS=--breakdown bash benchmarks/gpu_session.sh policy_graphs:70
#   POLICY_VARIANTS=anchor TRAIN_BATCHES=24,16 TRAIN_ARGS=--all-sizes bash benchmarks/gpu_session.sh policy:100 train:300
#
# Needs the wheels that `bash ../shared/tools/device_wheels.sh` stages into .whl (carried with the call).
set -u
OUT=${OUT:-/tmp/gpu_session_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
if [ -d .whl ] && [ -z "${NO_WHEELS:-}" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl || exit 1
fi
export PYTHONPATH=$PWD/.site:$PWD:${PYTHONPATH:-}
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,temperature.gpu --format=csv | tee "$OUT/gpu.txt"

for spec in "$@"; do
  stage=${spec%%:*}
  limit=${spec##*:}
  case $stage in
    check) cmd=(python3 -c "import jax, flax, optax, orbax.checkpoint, transformers, torch, mujoco, grain, ml_collections, tensorflow_datasets, array_record; from mujoco import mjx; import anchorvla_jax.evaluation.cli, anchorvla_jax.training.setup; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__, 'transformers', transformers.__version__, 'torch', torch.__version__)") ;;
    qwen) cmd=(env XLA_PYTHON_CLIENT_PREALLOCATE=false python3 benchmarks/qwen_3b_gpu.py --impls "${QWEN_IMPLS:-xla}" --out "$OUT/qwen_3b.json") ;;
    policy) cmd=(python3 benchmarks/policy_latency.py --variants "${POLICY_VARIANTS:-anchor4d,anchor}" ${POLICY_ARGS:-} --out "$OUT/policy_latency.json") ;;
    policy_graphs)
      # The same policy call with while loops and conditionals inside CUDA graphs too (XLA's default command
      # buffers cover fusions and library calls, not loops): tests whether launches bound the batch-1 call.
      cmd=(env "XLA_FLAGS=${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1"
           python3 benchmarks/policy_latency.py --variants "${GRAPH_VARIANTS:-anchor4d}" ${GRAPH_ARGS:---breakdown} --out "$OUT/policy_latency_graphs.json") ;;
    sim) cmd=(python3 -m anchorvla_jax.sim.bench --batch-sizes 1024 --image-size 224 --steps 10 --repeats 2 --modes physics,render) ;;
    eval) cmd=(python3 benchmarks/eval_full_gpu.py --out "$OUT/eval_full.json") ;;
    train)
      # Two bracketing sizes by card memory, then --fit: a line through their compiled memories predicts the
      # largest batch that fits, which is tried next (bisecting if the line was off). On the H100
      # (2026-12-15 08:52 UTC) the search from 44,32 ran 52, 56 and 60 (25.9 GiB of temporaries with 27.2 GiB
      # free after the 48 GiB state), so the H100 starts at 60,48. Each compile costs about 75 s there.
      mib=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)
      if [ "${mib:-0}" -gt 100000 ]; then batches=160,96; else batches=60,48; fi
      cmd=(python3 benchmarks/train_step_gpu.py --batch-sizes "${TRAIN_BATCHES:-$batches}" --fit --deadline-s $((limit - 130)) ${TRAIN_ARGS:-} --out "$OUT/train_step.json") ;;
    *) echo "unknown stage $stage"; continue ;;
  esac
  echo "=== $stage (limit ${limit}s) $(date -u +%H:%M:%S)"
  start=$SECONDS
  timeout -k 10 "$limit" "${cmd[@]}" > "$OUT/$stage.log" 2>&1
  rc=$?
  grep -v "^  \|^{\|^}\|Warning\|warn(" "$OUT/$stage.log" | tail -25
  echo "=== $stage rc=$rc in $((SECONDS - start))s"
done
