#!/usr/bin/env bash
# StreamVLN training on a SLURM GPU cluster: one JAX process per node (default) or per GPU.
#
#   sbatch --nodes=4 --gpus-per-node=8 launch/slurm_gpu.sh configs/streamvln_7b.yaml \
#       --data data/trajectory_data/R2R,data/trajectory_data/RxR train.init_checkpoint=ckpt/llava_video_7b \
#       train.out_dir=runs/stage1
#
# Everything after CONFIG goes to `streamvln-jax train` unchanged. Run from the repository root on a filesystem
# that every node mounts (the config, data folders, tokenizer and train.out_dir must be visible on every node).
#
# Environment (all optional):
#   PER=node|gpu   node (default): one process per node drives all its GPUs (JAX_LOCAL_DEVICE_IDS lists them);
#                  gpu: one process per GPU (srun --ntasks-per-node=<gpus>; JAX gives process SLURM_LOCALID its
#                  GPU of that index)
#   GPUS_PER_NODE  GPUs per node (default: SLURM_GPUS_ON_NODE, else SLURM_GPUS_PER_NODE, else 8)
#   VENV           virtual environment to activate (default .venv; skipped when absent)
#   SRUN_ARGS      extra srun arguments (e.g. "--cpu-bind=none")
#   XLA_PYTHON_CLIENT_MEM_FRACTION, XLA_FLAGS   passed on (GPU defaults below)
# jax.distributed.initialize() reads the coordinator (first node of SLURM_STEP_NODELIST, port from SLURM_JOB_ID;
# JAX_COORDINATOR_PORT overrides the port), the process count (SLURM_NTASKS) and index (SLURM_PROCID) itself.
# The global batch (train.batch_size) is split over the processes; each reads its own shard of the data.
#SBATCH --job-name=streamvln-jax
#SBATCH --nodes=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail

die() {
  echo "slurm_gpu.sh: error: $*" >&2
  exit 2
}

[[ $# -ge 1 ]] || die "usage: sbatch [options] launch/slurm_gpu.sh CONFIG [train arguments and key=value overrides]"
CONFIG=$1
shift
[[ -n "${SLURM_JOB_ID:-}" ]] || die "not inside a SLURM allocation (SLURM_JOB_ID is unset): submit with sbatch or run under salloc"
[[ -f "$CONFIG" ]] || die "config $CONFIG not found (run from the repository root, or give its path)"
PER=${PER:-node}
[[ "$PER" == node || "$PER" == gpu ]] || die "PER=$PER: expected node or gpu"
NODES=${SLURM_JOB_NUM_NODES:-${SLURM_NNODES:-1}}
GPUS_PER_NODE=${GPUS_PER_NODE:-${SLURM_GPUS_ON_NODE:-${SLURM_GPUS_PER_NODE:-8}}}
GPUS_PER_NODE=${GPUS_PER_NODE##*:}  # "h100:8" -> "8"
[[ "$GPUS_PER_NODE" =~ ^[1-9][0-9]*$ ]] || die "GPUS_PER_NODE=$GPUS_PER_NODE: expected a positive number"
VENV=${VENV:-.venv}
read -r -a EXTRA_SRUN <<< "${SRUN_ARGS:-}"

# shellcheck disable=SC1091  # the venv is created by the user, not part of the repository
if [[ -f "$VENV/bin/activate" ]]; then source "$VENV/bin/activate"; fi
command -v streamvln-jax > /dev/null || die "streamvln-jax is not installed here: pip install -e '.[jax]' (VENV=$VENV)"

if [[ "$PER" == gpu ]]; then
  TASKS_PER_NODE=$GPUS_PER_NODE
  DEVICES_PER_PROCESS=1
  unset JAX_LOCAL_DEVICE_IDS
else
  TASKS_PER_NODE=1
  DEVICES_PER_PROCESS=$GPUS_PER_NODE
  # JAX restricts an auto-detected SLURM process to the GPU numbered SLURM_LOCALID unless told otherwise.
  JAX_LOCAL_DEVICE_IDS=$(seq -s, 0 $((GPUS_PER_NODE - 1)))
  export JAX_LOCAL_DEVICE_IDS
fi
PROCESSES=$((NODES * TASKS_PER_NODE))

# Resolve and check the run here (config, data folders, tokenizer, mesh, batch split) before any GPU is used.
PLAN=$(streamvln-jax train --config "$CONFIG" --plan "$PROCESSES,$DEVICES_PER_PROCESS" "$@") || die "the run does not resolve (see above)"
OUT_DIR=$(sed -n 's/^out_dir=//p' <<< "$PLAN")
mapfile -t INPUTS < <(sed -n 's/^\(data\|tokenizer\)=//p' <<< "$PLAN" | grep -v '^(synthetic)$' || true)

# Every node must see the inputs and the very same output folder: a marker written here must be visible there.
mkdir -p "$OUT_DIR" || die "cannot create train.out_dir $OUT_DIR"
MARKER="$OUT_DIR/.launch-check-$SLURM_JOB_ID"
touch "$MARKER" || die "train.out_dir $OUT_DIR is not writable"
# shellcheck disable=SC2016  # expands in the per-node bash, with the paths as its arguments
CHECK='for p in "$@"; do [[ -e "$p" ]] || { echo "slurm_gpu.sh: error: $p is not visible on node $(hostname) (it must be on a filesystem shared by all nodes)" >&2; exit 3; }; done'
srun --nodes="$NODES" --ntasks-per-node=1 --kill-on-bad-exit=1 "${EXTRA_SRUN[@]}" \
  bash -c "$CHECK" check "$(realpath "$CONFIG")" "${INPUTS[@]}" "$MARKER" || die "an input or train.out_dir is not shared by every node (see above)"
rm -f "$MARKER"

# XLA on GPU: leave some memory for NCCL and the data workers; use the latency-hiding scheduler for FSDP.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_latency_hiding_scheduler=true"
export TOKENIZERS_PARALLELISM=false

echo "slurm_gpu.sh: job $SLURM_JOB_ID: $NODES node(s) x $TASKS_PER_NODE process(es) = $PROCESSES JAX processes, $DEVICES_PER_PROCESS GPU(s) each (PER=$PER)"
mapfile -t PLAN_LINES <<< "$PLAN"
printf 'slurm_gpu.sh:   %s\n' "${PLAN_LINES[@]}"
srun --nodes="$NODES" --ntasks-per-node="$TASKS_PER_NODE" --kill-on-bad-exit=1 "${EXTRA_SRUN[@]}" \
  streamvln-jax train --config "$CONFIG" --no-progress "$@"
