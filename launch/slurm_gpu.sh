#!/usr/bin/env bash
# StreamVLN training on a SLURM GPU cluster: one JAX process per node (default) or per GPU.
#
#   sbatch --nodes=4 --gpus-per-node=8 launch/slurm_gpu.sh configs/streamvln_7b.yaml \
#       --data data/trajectory_data/R2R,data/trajectory_data/RxR train.init_checkpoint=ckpt/llava_video_7b
#
# One process per node (PER=node, the default): the process drives all GPUs of its node; srun starts
#   --ntasks-per-node=1. One process per GPU (PER=gpu): --ntasks-per-node=<gpus>, each process sees one GPU
#   (CUDA_VISIBLE_DEVICES is set by SLURM's --gpus-per-task=1). Either way jax.distributed.initialize() reads
#   the coordinator, process count and index from SLURM's environment (SLURM_NTASKS > 1), so no arguments.
# The global batch (train.batch_size) is split over processes; each process reads its own shard of the data.
# Outputs (checkpoints, metrics, TensorBoard) go to train.out_dir, which must be on a shared filesystem.
#SBATCH --job-name=streamvln-jax
#SBATCH --nodes=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --output=logs/%x-%j.out
set -euo pipefail

CONFIG=${1:?usage: slurm_gpu.sh CONFIG [train args and key=value overrides]}
shift
PER=${PER:-node}
GPUS_PER_NODE=${SLURM_GPUS_ON_NODE:-${SLURM_GPUS_PER_NODE:-8}}
GPUS_PER_NODE=${GPUS_PER_NODE##*:}  # "h100:8" -> "8"
VENV=${VENV:-.venv}

if [[ -f "$VENV/bin/activate" ]]; then source "$VENV/bin/activate"; fi
mkdir -p logs

# XLA on GPU: leave some memory for NCCL and the data workers; use the latency-hiding scheduler for FSDP.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}
export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_latency_hiding_scheduler=true"
export TOKENIZERS_PARALLELISM=false

if [[ "$PER" == "gpu" ]]; then
  TASKS=(--ntasks-per-node="$GPUS_PER_NODE" --gpus-per-task=1)
else
  TASKS=(--ntasks-per-node=1)
fi

echo "nodes=$SLURM_JOB_NUM_NODES per=$PER gpus/node=$GPUS_PER_NODE config=$CONFIG"
srun "${TASKS[@]}" --kill-on-bad-exit=1 \
  streamvln-jax train --config "$CONFIG" --no-progress "$@"
