"""Two JAX processes on localhost (CPU collectives, a local coordinator) run sharded train steps and agree on the
loss. (The single-process equivalence of a sharded step is tested in test_train_step.py.)"""

import json
import os
import socket
import subprocess
import sys

from train_helpers import ROOT

STEPS = 3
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

    losses = results[0]["losses"]
    assert all(0.0 < l < 20.0 for l in losses) and losses[-1] < losses[0]  # real, training steps
