#!/usr/bin/env bash
# Every --gpu-7b benchmark on one GPU, in under 12 minutes on an H100, into one JSON and one markdown table.
#
#   tools/gpu_check.sh [OUT_DIR]          # default runs/gpu_check; writes gpu_check.json and gpu_check.md there
#
# Steps (each under its own time limit, so one that hangs or runs out of memory costs only its slot; a step
# that fails is recorded as such and the rest still run):
#   agent   tools/bench_agent.py --gpu-7b      7B turn latency at batch 1 (p50/p90 over 3 windows; window-start
#                                              turns apart), turns/s at batch 32
#   model   tools/bench_model.py --gpu-7b      window-start prefill (2,115 tokens: the 7B agent's start chunk)
#                                              and decode ms/step over a 1,900-token context, batch 1
#   train   tools/bench_train.py --gpu-7b      train step at 7B width, 4 LLM + 4 tower layers (fits one GPU):
#                                              step time, tokens/s, MFU
#   train_vs_torch  tools/bench_train.py --vs-torch --sizes 7b   our train step beside transformers + torch
#                                              AdamW (eager, torch.compile) at 7B width, 2 LLM + 2 tower layers,
#                                              bf16 compute: p50 step, tokens/s, MFU of each, equal loss at step 1
#   eval    tools/bench_eval.py --gpu-7b       jitted rollout episodes/h at batch 32 (64-step episodes)
#   aot     tools/aot_memory.py                XLA's memory analysis of the 7B agent turn at batch 32, bfloat16
#                                              (only with time left in the 12 minutes)
# Then tools/gpu_report.py merges the step JSONs. Put the table in docs/benchmarks_gpu.md with the device named.
set -u
cd "$(dirname "$0")/.." || exit 2
OUT=${1:-runs/gpu_check}
mkdir -p "$OUT"
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # each step is its own process; let XLA take what it needs
BACKEND=$(python -c "import jax; print(jax.default_backend())" 2>/dev/null)
if [ "$BACKEND" != "gpu" ]; then
  echo "gpu_check: JAX's default backend is '$BACKEND', not gpu; nothing measured" >&2
  exit 2
fi
START=$SECONDS

step() {  # step NAME LIMIT_S command...
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit}s): $*"
  local began=$SECONDS
  timeout --signal=KILL "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "{\"rc\": $rc, \"seconds\": $((SECONDS - began)), \"limit_s\": $limit}" > "$OUT/$name.status.json"
  tail -n 15 "$OUT/$name.log"
}

step agent 170 python tools/bench_agent.py --gpu-7b --json "$OUT/agent.json"
step model 80 python tools/bench_model.py --gpu-7b --batches 1 --prefill 2115 --decode-steps 32 --context 1900 \
  --capacity 4096 --json "$OUT/model.json"
step train 100 python tools/bench_train.py --gpu-7b --layers 4 --steps 3 --json "$OUT/train.json"
step train_vs_torch 240 python tools/bench_train.py --vs-torch --sizes 7b --steps 3 --case-dir "$OUT/vs_torch" \
  --json "$OUT/train_vs_torch.json"
step eval 110 python tools/bench_eval.py --gpu-7b --max-steps 64 --out "$OUT/eval.json"
LEFT=$((705 - (SECONDS - START)))
if [ "$LEFT" -gt 30 ]; then
  step aot "$LEFT" python tools/aot_memory.py --parts agent --batches 32 --dtype bfloat16 --json "$OUT/aot.json"
fi
python tools/gpu_report.py "$OUT"
echo "gpu_check: $((SECONDS - START)) s"
