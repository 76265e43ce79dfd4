"""The quickstart pipeline at a small size: every stage produces its files and the table has every row."""

import argparse
import json
import os

import pytest

from streamvln_jax import quickstart
from streamvln_jax.errors import UserError


def test_quickstart_small_end_to_end(tmp_path, capsys):
    out = tmp_path / "qs"
    args = argparse.Namespace(out=str(out), size="small", config=None, seed=0, overrides=[])
    assert quickstart.run(args) == 0
    for path in ("data/episodes/train/train.json.gz", "data/episodes/val_unseen/val_unseen.json.gz",
                 "tokenizer/tokenizer.json", "trajectories/annotations.json", "untrained/model.yaml",
                 "train_round0/model.yaml", "dagger1/annotations.json",  # the small size runs one DAgger round
                 "train/model.yaml", "train/metrics.jsonl", "train/loss.png", "results.md", "quickstart.json"):
        assert (out / path).exists(), path
    report = json.loads((out / "quickstart.json").read_text())
    # round 1 trains on the oracle's and the DAgger trajectories, starting from round 0's model
    dagger = json.loads((out / "dagger1" / "annotations.json").read_text())
    assert len(dagger) == len(json.loads((out / "trajectories" / "annotations.json").read_text()))
    metrics = [json.loads(line) for line in (out / "train" / "metrics.jsonl").read_text().splitlines() if line]
    assert [m["step"] for m in metrics][-1] == quickstart.SIZES["small"]["rounds"][1]
    assert [r["policy"] for r in report["rows"]] == ["random", "untrained model", "trained model", "oracle"]
    assert all(r["episodes"] == report["val_episodes"] > 0 for r in report["rows"])
    assert report["video"] and os.path.exists(report["video"])
    table = capsys.readouterr().out
    for label in ("random", "untrained model", "trained model", "oracle", "NE (m)", "nDTW"):
        assert label in table
    # A second run reuses every stage and reproduces the same table.
    assert quickstart.run(args) == 0
    again = json.loads((out / "quickstart.json").read_text())
    assert again["rows"] == report["rows"]


def test_rounds_and_beta_options():
    args = argparse.Namespace(size="default", rounds="300,150", beta=0.25)
    size = quickstart._size(args)
    assert size["rounds"] == (300, 150) and size["beta"] == 0.25
    assert quickstart._size(argparse.Namespace(size="small"))["rounds"] == quickstart.SIZES["small"]["rounds"]
    for bad in ("300,x", "300,0"):
        with pytest.raises(UserError, match="--rounds"):
            quickstart._size(argparse.Namespace(size="default", rounds=bad, beta=None))


def _diagnose_module():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "tools", "diagnose_policy.py")
    spec = importlib.util.spec_from_file_location("diagnose_policy", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_diagnose_reads_actions_back_from_simulator_poses():
    """The label-alignment check of tools/diagnose_policy.py classifies the camera motion between the poses the
    simulator gives for a known action sequence, a blocked FORWARD (no motion) included."""
    import numpy as np

    from streamvln_jax.sim import geometry

    diagnose = _diagnose_module()
    actions = [1, 1, 2, 2, 3, 1, 1]  # FORWARD, LEFT, RIGHT; the last FORWARD is blocked by a wall
    position, yaw, poses = np.zeros(3, np.float32), 0.3, []
    for t, action in enumerate([None, *actions]):
        if action == 1 and t < len(actions):
            position = position + np.float32(0.25) * np.array([-np.sin(yaw), 0.0, -np.cos(yaw)], np.float32)
        yaw += {2: np.radians(15.0), 3: -np.radians(15.0)}.get(action, 0.0)
        poses.append(np.asarray(geometry.camera_to_world(position, np.float32(yaw), 1.25)))
    motion = diagnose.observed_motion(np.stack(poses))
    assert motion.tolist() == [1, 1, 2, 2, 3, 1, 0]
    np.testing.assert_allclose(diagnose.camera_yaw(np.stack(poses))[0], 0.3, atol=1e-5)
