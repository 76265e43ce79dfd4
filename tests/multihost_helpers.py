"""Shared by the multi-process training tests: real GridWorld-CE trajectories (made once per session with the
CLI, as a user would), the tiny config of those runs (one layer each), and a JAX compilation cache shared by every
run of the session (tests/conftest.py's folder, shared with the other workers: process 0 of a run loads the programs
an earlier run compiled; process 1 compiles its own, see OVERRIDES)."""

from __future__ import annotations

import fcntl
import json
import os
import random
import socket
import subprocess
import sys
from pathlib import Path

from train_helpers import ROOT, TINY

from streamvln_jax.testing import ONE_LAYER

STEPS = 4
# Short windows (8 steps, 2 memory frames, 4 frame slots): 176-248 tokens on the collected data, so two buckets
# split them. With data.seed=0 the two shards pick different buckets at steps 1-3 (see the first test) while every
# global batch of these windows needs 256: one compiled step per run (the mixture of tests/test_train_multiprocess.py
# adds shorter samples, so its runs can compile a second one). A constant LR (no warm-up, min = peak). tensor=2 and fsdp=2
# shard the params over both processes. One layer each: process 0's programs come from the session's compilation
# cache, but JAX keys them by each process's view of the devices and writes the cache from process 0 only, so
# process 1 compiles the step in every run while process 0 waits (7.3 s instead of 9.4 s with the 2 layers).
OVERRIDES = [*ONE_LAYER, "data.seed=0", "data.num_frames=8",
             "agent.memory_frames=2", "data.max_frames_per_sample=4", "data.length_buckets=[232,256]",
             "data.augment=false", "train.batch_size=4", "train.warmup_ratio=0", "train.min_learning_rate=1e-3",
             "train.log_every=1", "mesh.data=1", "mesh.fsdp=2", "mesh.tensor=2", f"train.steps={STEPS}",
             "train.checkpoint_every=2", "train.keep_checkpoints=0"]
VENV_BIN = os.path.dirname(sys.executable)


def gridworld_data(tmp_path_factory) -> tuple[str, str]:
    """(trajectory folder, tokenizer folder): make-episodes --num-scenes 3 --episodes-per-scene 3, then collect. Made
    once per session: pytest-xdist's workers share it (their temp folders are subfolders of the session's), the
    first one to need it builds it under a lock while the other waits."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    with open(base / "gridworld_ce.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        return _build_gridworld_data(base / "gridworld_ce")


def _build_gridworld_data(root: Path) -> tuple[str, str]:
    traj, tok = root / "trajectories", root / "tokenizer"
    if (traj / "annotations.json").exists() and (tok / "tokenizer.json").exists():
        return str(traj), str(tok)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cli = [sys.executable, "-m", "streamvln_jax.cli"]
    for cmd in (["make-episodes", "--out", str(root / "episodes"), "--num-scenes", "3", "--episodes-per-scene", "3"],
                ["collect", "--config", TINY, "--episodes", str(root / "episodes/episodes/train/train.json.gz"),
                 "--out", str(traj), "--no-progress"]):
        proc = subprocess.run(cli + cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
    from streamvln_jax.sim.episodes_gen import instruction_corpus
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    build_tiny_tokenizer(instruction_corpus(), vocab_size=1024, out_dir=str(tok))
    return str(traj), str(tok)


def xla_flags(devices: int) -> str:
    """The suite's XLA flags (tests/conftest.py) with `devices` fake CPU devices instead of its 8."""
    kept = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    return " ".join([*kept, f"--xla_force_host_platform_device_count={devices}"])


def run_env(tmp_path_factory, **extra: str) -> dict:
    """The caller's environment without the test process's device flags, with the session's compilation cache."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    cache = os.environ.get("STREAMVLN_TEST_JAX_CACHE", str(tmp_path_factory.getbasetemp() / "jax_cache"))
    env.update(JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1",
               TOKENIZERS_PARALLELISM="false")
    env.update(extra)
    return env


def free_port(low: int = 20000, high: int = 60000) -> int:
    for _ in range(200):
        port = random.randint(low, high)
        with socket.socket() as s:
            try:
                s.bind(("localhost", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def process_records(out: str | Path) -> dict[int, dict[int, dict]]:
    """process index -> step -> {loss, batch, sample_ids} (train --record-batches; a resume appends, last wins)."""
    records = {}
    for path in sorted(Path(out).glob("batches/process-*.jsonl")):
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        records[int(path.stem.split("-")[1])] = {r["step"]: r for r in rows}
    return records


def losses(out: str | Path) -> dict[int, float]:
    from streamvln_jax.train.monitor import read_metrics

    return {r["step"]: r["loss"] for r in read_metrics(Path(out) / "metrics.jsonl")}
