#!/usr/bin/env bash
# StreamVLN training on a TPU VM pod slice: the same command on every worker (gcloud ... ssh --worker=all).
#
#   SETUP=1 TPU=my-v5p-64 ZONE=us-east5-a launch/tpu_pod.sh configs/streamvln_7b.yaml \
#       --data /mnt/data/trajectory_data/R2R,/mnt/data/trajectory_data/RxR \
#       train.init_checkpoint=/mnt/ckpt/llava_video_7b train.out_dir=/mnt/runs/stage1
#
# Each worker is one JAX process driving its local chips; `--multi-host` makes every worker call
# jax.distributed.initialize(), which finds the coordinator (worker 0) and the worker's index from the TPU VM
# metadata. CONFIG is relative to the repository copy on the workers (REMOTE_DIR). Data folders, the tokenizer and
# train.out_dir must be absolute paths every worker sees (a mounted bucket or NFS): a relative train.out_dir would
# land in each worker's own copy of the repository, so the script refuses one that is not shared.
#
# Environment:
#   TPU, ZONE       the TPU VM name and zone (required); PROJECT: its project (default: gcloud's)
#   REMOTE_DIR      the repository copy on each worker, relative to its home (default streamvln-jax)
#   SETUP=1         first copy this repository to every worker (a tarball of git's tracked and untracked,
#                   non-ignored files) and install the training stack into REMOTE_DIR/.venv:
#                   pip install $PIP_ARGS "$JAX_PIP_SPEC" -e '.[jax]'
#   JAX_PIP_SPEC    the JAX requirement installed by SETUP (default 'jax[tpu]'; e.g. 'jax[tpu]==0.10.2')
#   PIP_ARGS        extra pip arguments for SETUP (e.g. "--no-index --find-links /mnt/wheels")
#   PYTHON          the interpreter that creates the venv on the workers (default python3; the training stack
#                   needs Python 3.11 or later)
set -euo pipefail

die() {
  echo "tpu_pod.sh: error: $*" >&2
  exit 2
}

[[ $# -ge 1 ]] || die "usage: TPU=name ZONE=zone [SETUP=1] launch/tpu_pod.sh CONFIG [train arguments and key=value overrides]"
CONFIG=$1
shift
TPU=${TPU:-}
ZONE=${ZONE:-}
[[ -n "$TPU" ]] || die "set TPU to the TPU VM name"
[[ -n "$ZONE" ]] || die "set ZONE to its zone"
command -v gcloud > /dev/null || die "gcloud is not installed (https://cloud.google.com/sdk/docs/install)"
PROJECT_ARGS=()
if [[ -n "${PROJECT:-}" ]]; then PROJECT_ARGS=(--project "$PROJECT"); fi
REMOTE_DIR=${REMOTE_DIR:-streamvln-jax}
JAX_PIP_SPEC=${JAX_PIP_SPEC:-jax[tpu]}
PIP_ARGS=${PIP_ARGS:-}
PYTHON=${PYTHON:-python3}
REPO=$(cd "$(dirname "$0")/.." && pwd)
if [[ "${SETUP:-0}" == 1 && ! -f "$REPO/$CONFIG" ]]; then
  die "config $CONFIG not found in $REPO (CONFIG is relative to the repository root, which SETUP copies)"
fi

ssh_all() {
  gcloud compute tpus tpu-vm ssh "$TPU" --zone "$ZONE" "${PROJECT_ARGS[@]}" --worker=all --command "$1"
}

if [[ "${SETUP:-0}" == "1" ]]; then
  TARBALL=$(mktemp -t streamvln-jax-XXXXXX.tar.gz)
  trap 'rm -f "$TARBALL"' EXIT
  if git -C "$REPO" rev-parse --is-inside-work-tree > /dev/null 2>&1; then
    (cd "$REPO" && git ls-files -z --cached --others --exclude-standard \
      | tar -czf "$TARBALL" --ignore-failed-read --null -T -) || die "cannot pack $REPO"
  else  # not a git checkout: everything but virtual environments and caches
    tar -czf "$TARBALL" -C "$REPO" --exclude=.git --exclude=.venv --exclude=__pycache__ . || die "cannot pack $REPO"
  fi
  gcloud compute tpus tpu-vm scp "$TARBALL" "$TPU:streamvln-jax.tar.gz" --zone "$ZONE" "${PROJECT_ARGS[@]}" --worker=all
  # shellcheck disable=SC2016  # $HOME and the rest expand on the workers
  ssh_all "set -e; mkdir -p ~/$(printf %q "$REMOTE_DIR") && cd ~/$(printf %q "$REMOTE_DIR") && tar -xzf ~/streamvln-jax.tar.gz && \
    $(printf %q "$PYTHON") -m venv .venv && . .venv/bin/activate && pip install -q -U pip $PIP_ARGS && \
    pip install $PIP_ARGS $(printf %q "$JAX_PIP_SPEC") -e '.[jax]' && \
    python -c 'import streamvln_jax.train.trainer, optax, orbax.checkpoint, grain, transformers' && \
    echo \"tpu_pod.sh: \$(hostname): training stack installed in \$PWD/.venv\""
fi

ARGS=$(printf ' %q' "$@")
QCONFIG=$(printf %q "$CONFIG")
CD="cd ~/$(printf %q "$REMOTE_DIR") && . .venv/bin/activate"
# On every worker: the run resolves (config, inputs, mesh request) and train.out_dir is absolute; each worker leaves
# a marker there and must then see one per worker.
MARKER_DIR=.launch-check-$(date +%s)-$$
PLAN=$(ssh_all "$CD && plan=\$(streamvln-jax train --config $QCONFIG --plan 0,0 $ARGS) && out=\$(sed -n 's/^out_dir=//p' <<< \"\$plan\") && \
  mkdir -p \"\$out/$MARKER_DIR\" && touch \"\$out/$MARKER_DIR/\$(hostname)-\$\$\" && echo \"\$plan\"") \
  || die "the run does not resolve on every worker (see above)"
WORKERS=$(grep -c '^config=' <<< "$PLAN" || true)
OUT_DIR=$(sed -n 's/^out_dir=//p' <<< "$PLAN" | sort -u)
[[ $(wc -l <<< "$OUT_DIR") -eq 1 ]] || die "the workers resolve train.out_dir differently: $(tr '\n' ' ' <<< "$OUT_DIR")(use an absolute path on a shared mount)"
SEEN=$(ssh_all "ls -1 $(printf %q "$OUT_DIR/$MARKER_DIR") | wc -l") || die "cannot list $OUT_DIR/$MARKER_DIR on every worker"
for n in $SEEN; do
  [[ "$n" -eq "$WORKERS" ]] || die "train.out_dir $OUT_DIR is not shared: a worker sees $n of the $WORKERS workers' markers (mount it on every worker)"
done
ssh_all "rm -rf $(printf %q "$OUT_DIR/$MARKER_DIR")" > /dev/null

echo "tpu_pod.sh: $TPU ($ZONE): $WORKERS worker(s), one JAX process each; the trainer logs each process's devices and the resolved mesh"
sort -u <<< "$PLAN" | sed 's/^/tpu_pod.sh:   /'
ssh_all "$CD && export TOKENIZERS_PARALLELISM=false && \
  streamvln-jax train --multi-host --config $QCONFIG --no-progress $ARGS 2>&1 | tee -a train-\$(hostname).log; exit \${PIPESTATUS[0]}"
