"""Two JAX processes on localhost (CPU collectives, a local coordinator) run sharded train steps and agree on the
loss, which also matches one process driving the same (1, 2, 2) mesh over 4 devices."""

import json
import os
import socket
import subprocess
import sys

import jax
import pytest

from streamvln_jax.train import optimizer as opt_lib
from streamvln_jax.train import sharding as shd
from streamvln_jax.train import step as step_lib
from streamvln_jax.train.synthetic import SyntheticWindows
from train_helpers import ROOT, tiny_config

STEPS = 2
WORKER = os.path.join(os.path.dirname(__file__), "train_multiprocess_worker.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_agree_on_the_loss(tmp_path):
    port = _free_port()
    outs = [tmp_path / f"p{i}.json" for i in range(2)]
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    procs = [subprocess.Popen([sys.executable, WORKER, str(i), str(port), str(outs[i]), str(STEPS)], cwd=ROOT,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    try:
        logs = [p.communicate(timeout=300)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(log[-2000:] for log in logs)
    results = [json.loads(o.read_text()) for o in outs]
    assert [r["processes"] for r in results] == [2, 2] and results[0]["devices"] == 4
    assert results[0]["losses"] == results[1]["losses"]  # one global computation, replicated metrics

    # The same steps from one process over 4 of the local fake devices.
    config = tiny_config("train.batch_size=4", "mesh.data=1", "mesh.fsdp=2", "mesh.tensor=2",
                         "train.warmup_ratio=0")
    mesh = shd.make_mesh(config.mesh, jax.devices()[:4])
    optimizer = opt_lib.make_optimizer(config.train, STEPS, config.model)
    state = step_lib.init_state(config, mesh, optimizer)
    train_step = step_lib.make_train_step(config, mesh, optimizer, STEPS)
    batches = SyntheticWindows(config, 4, num_windows=8)
    for want in results[0]["losses"]:
        state, metrics = train_step(state, shd.global_batch(mesh, step_lib.select_batch(next(batches))))
        assert float(metrics["loss"]) == pytest.approx(want, rel=1e-5)
