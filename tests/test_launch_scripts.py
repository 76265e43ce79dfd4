"""The launch scripts, unmodified, with stand-ins for the cluster tools (tests/fakes): a fake `srun` that starts the
job step's tasks locally with SLURM's task environment, and a fake `gcloud` whose `tpu-vm ssh --worker=all` runs the
command once per worker (a folder standing in for each worker's home). Each launches a short CPU training of the
tiny config (one layer each) on real GridWorld-CE trajectories: 2 processes of 2 fake devices each. The TPU run
also does the SETUP=1 install into a fresh virtual environment per worker. Both scripts pass shellcheck and refuse
bad runs before training, with a message naming what is wrong."""

import os
import shutil
import site
import subprocess
import sys

import numpy as np
import pytest
from multihost_helpers import (
    OVERRIDES,
    STEPS,
    VENV_BIN,
    free_port,
    gridworld_data,
    losses,
    process_records,
    run_env,
    xla_flags,
)
from train_helpers import ROOT

FAKES = os.path.join(ROOT, "tests", "fakes")
SLURM = os.path.join(ROOT, "launch", "slurm_gpu.sh")
TPU = os.path.join(ROOT, "launch", "tpu_pod.sh")
TIMEOUT = 900


def _slurm_env(tmp_path_factory, **extra):
    port = free_port(61440, 65535)  # jax derives the coordinator port from the job id: id % 4096 + 61440
    return run_env(tmp_path_factory, PATH=f"{FAKES}:{VENV_BIN}:{os.environ['PATH']}",
                   SLURM_JOB_ID=str(4096 * 7 + port - 61440), SLURM_JOB_NUM_NODES="2", SLURM_GPUS_ON_NODE="2",
                   VENV=os.path.dirname(VENV_BIN), JAX_PLATFORMS="cpu",
                   XLA_FLAGS=xla_flags(2), **extra)


def _tpu_env(tmp_path_factory, workers_root, **extra):
    python = getattr(sys, "_base_executable", sys.executable)  # the interpreter the workers' venvs are made from
    return run_env(tmp_path_factory, PATH=f"{FAKES}:{os.environ['PATH']}", FAKE_TPU_ROOT=str(workers_root),
                   FAKE_TPU_WORKERS="2", FAKE_TPU_DEVICES="2", XLA_FLAGS=xla_flags(2), TPU="test-pod", ZONE="local-a",
                   PYTHON=python,
                   # No download: the workers' pip finds the packages of this environment on PYTHONPATH.
                   PYTHONPATH=site.getsitepackages()[0], JAX_PIP_SPEC="jax",
                   PIP_ARGS="--no-index --no-build-isolation", **extra)


def _run(script, args, env, cwd=ROOT, timeout=TIMEOUT):
    return subprocess.run(["bash", script, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    data, tok = gridworld_data(tmp_path_factory)
    root = tmp_path_factory.mktemp("launch")
    args = ["--data", data, "--tokenizer", tok, "--record-batches", *OVERRIDES]
    slurm = _run(SLURM, ["configs/tiny.yaml", "--out", str(root / "slurm_run"), *args],
                 _slurm_env(tmp_path_factory))
    assert slurm.returncode == 0, slurm.stdout[-3000:] + slurm.stderr[-3000:]
    tpu = _run(TPU, ["configs/tiny.yaml", "--out", str(root / "tpu_run"), *args],
               _tpu_env(tmp_path_factory, root / "workers", SETUP="1"))
    assert tpu.returncode == 0, tpu.stdout[-3000:] + tpu.stderr[-3000:]
    return {"root": root, "data": data, "tok": tok, "slurm": slurm, "tpu": tpu}


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck is not installed (apt-get install shellcheck)")
def test_launch_scripts_pass_shellcheck():
    proc = subprocess.run(["shellcheck", SLURM, TPU], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout


def _check_training(out, log):
    for i in range(2):
        assert f"process {i} of 2" in log and "mesh data=1 x fsdp=2 x tensor=2 (4 devices)" in log, log[-3000:]
    records = process_records(out)
    assert sorted(records) == [0, 1]
    for step in range(1, STEPS + 1):
        assert records[0][step]["loss"] == records[1][step]["loss"], step
    run = losses(out)
    assert sorted(run) == list(range(1, STEPS + 1)) and run[STEPS] < 0.9 * run[1], run
    assert (out / "checkpoints" / str(STEPS) / "data" / "process_1-of-2.json").exists()
    return run


def test_slurm_script_prints_the_layout_and_trains(launched):
    out = launched["slurm"].stdout
    assert "2 node(s) x 1 process(es) = 2 JAX processes, 2 GPU(s) each (PER=node)" in out, out[-3000:]
    assert "slurm_gpu.sh:   mesh=data=1 x fsdp=2 x tensor=2" in out
    assert f"slurm_gpu.sh:   data={launched['data']}" in out
    _check_training(launched["root"] / "slurm_run", out + launched["slurm"].stderr)


def test_tpu_script_installs_the_training_stack_and_trains(launched):
    out = launched["tpu"].stdout + launched["tpu"].stderr
    workers = launched["root"] / "workers" / "test-pod"
    assert out.count("training stack installed in") == 2, out[-3000:]
    assert "Requirement already satisfied: optax" in out  # SETUP asked for the [jax] extra, not the bare client
    for i in range(2):
        repo = workers / f"worker-{i}" / "streamvln-jax"
        assert (repo / ".venv" / "bin" / "streamvln-jax").exists()
        assert f"config={repo}/configs/tiny.yaml" in out  # each worker ran its own copy
        (log,) = repo.glob("train-*.log")  # the script's per-worker log
        assert f"process {i} of 2" in log.read_text()
    assert "2 worker(s), one JAX process each" in out
    run = _check_training(launched["root"] / "tpu_run", out)
    slurm = losses(launched["root"] / "slurm_run")
    np.testing.assert_allclose([run[s] for s in sorted(run)], [slurm[s] for s in sorted(slurm)], rtol=1e-6)


def test_slurm_script_refuses_bad_runs_before_training(launched, tmp_path_factory, tmp_path):
    data, tok = launched["data"], launched["tok"]
    env = _slurm_env(tmp_path_factory)
    base = ["--data", data, "--tokenizer", tok, "--out", str(tmp_path / "out"), *OVERRIDES]
    cases = [
        (["configs/tiny.yaml", *base], {"SLURM_JOB_ID": ""}, "not inside a SLURM allocation"),
        (["configs/nope.yaml", *base], {}, "config configs/nope.yaml not found"),
        (["configs/tiny.yaml", *base, "--data", str(tmp_path / "missing")], {}, f"data folder {tmp_path}/missing"),
        (["configs/tiny.yaml", *base, "train.batch_size=3"], {"PER": "gpu", "SLURM_JOB_NUM_NODES": "1"},
         "train.batch_size=3 must divide by the 2 processes"),
        (["configs/tiny.yaml", *base, "--out", str(tmp_path / "file" / "out")], {}, "cannot create train.out_dir"),
    ]
    (tmp_path / "file").write_text("not a folder")
    for args, extra, message in cases:
        proc = _run(SLURM, args, {**env, **extra}, timeout=120)
        assert proc.returncode != 0 and message in proc.stderr, (args, extra, proc.stderr[-2000:])
        assert "process 0 of" not in proc.stderr + proc.stdout  # no training started


def test_tpu_script_refuses_an_output_folder_the_workers_do_not_share(launched, tmp_path_factory, tmp_path):
    env = _tpu_env(tmp_path_factory, launched["root"] / "workers")  # the workers installed by the SETUP run
    args = ["configs/tiny.yaml", "--data", launched["data"], "--tokenizer", launched["tok"], *OVERRIDES]
    proc = _run(TPU, [*args, "train.out_dir=runs/relative"], env, timeout=300)
    assert proc.returncode != 0 and "use an absolute path on a shared mount" in proc.stderr, proc.stderr[-2000:]
    proc = _run(TPU, [*args, "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")], env, timeout=300)
    assert proc.returncode != 0 and f"data folder {tmp_path}/missing: no annotations.json" in proc.stderr
    proc = _run(TPU, args, {**env, "TPU": ""}, timeout=60)
    assert proc.returncode != 0 and "set TPU to the TPU VM name" in proc.stderr
