#!/usr/bin/env bash
# StreamVLN training on a TPU VM pod slice: the same command on every worker (gcloud ... --worker=all).
#
#   TPU=my-v5p-64 ZONE=us-east5-a launch/tpu_pod.sh configs/streamvln_7b.yaml \
#       --data gs-fuse/trajectory_data/R2R,gs-fuse/trajectory_data/RxR train.init_checkpoint=/mnt/ckpt/llava7b \
#       train.out_dir=/mnt/runs/stage1
#
# Each worker is one JAX process driving its local chips; jax.distributed.initialize() finds the coordinator and
# the process index on TPU VMs itself. Data folders and train.out_dir must be visible from every worker (a
# mounted bucket or NFS). SETUP=1 first installs the repo on every worker (rsync from here + pip install).
set -euo pipefail

CONFIG=${1:?usage: TPU=name ZONE=zone tpu_pod.sh CONFIG [train args and key=value overrides]}
shift
TPU=${TPU:?set TPU to the TPU VM name}
ZONE=${ZONE:?set ZONE to its zone}
PROJECT_ARGS=()
if [[ -n "${PROJECT:-}" ]]; then PROJECT_ARGS=(--project "$PROJECT"); fi
REMOTE_DIR=${REMOTE_DIR:-streamvln-jax}

ssh_all() {
  gcloud compute tpus tpu-vm ssh "$TPU" --zone "$ZONE" "${PROJECT_ARGS[@]}" --worker=all --command "$1"
}

if [[ "${SETUP:-0}" == "1" ]]; then
  gcloud compute tpus tpu-vm scp --recurse . "$TPU:~/$REMOTE_DIR" --zone "$ZONE" "${PROJECT_ARGS[@]}" --worker=all
  ssh_all "cd ~/$REMOTE_DIR && python3 -m venv .venv && . .venv/bin/activate && pip install -q -U pip && \
           pip install -q 'jax[tpu]' -e ."
fi

ARGS=$(printf ' %q' "$@")
ssh_all "cd ~/$REMOTE_DIR && . .venv/bin/activate && export TOKENIZERS_PARALLELISM=false && \
         streamvln-jax train --config $CONFIG --no-progress $ARGS 2>&1 | tee -a train-\$(hostname).log"
