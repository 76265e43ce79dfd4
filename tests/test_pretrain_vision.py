"""tools/pretrain_vision.py: the tower learns each patch's depth from its pixels on held-out frames, and the model
folder it writes is the trainer's random initialisation except for the tower, loadable as train.init_checkpoint."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

from streamvln_jax.data import trajectories
from streamvln_jax.model import load_pretrained
from streamvln_jax.model.params import host_init_params
from train_helpers import write_tokenizer

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
import pretrain_vision  # noqa: E402

PALETTE = np.array([[200, 60, 60], [60, 200, 60], [60, 60, 200]], np.uint8)
PALETTE_DEPTH = np.array([0.5, 4.0, 1.5])  # a colour names its depth: each patch shows one colour


def _write_folder(folder, episodes: int, seed: int) -> None:
    """Frames of 8x8 patches, each one palette colour; the depth of a patch is its colour's."""
    rng = np.random.default_rng(seed)
    records = []
    for e in range(episodes):
        labels = rng.integers(0, 3, size=(6, 8, 8))
        rgb = [np.kron(PALETTE[k], np.ones((14, 14, 1), np.uint8)) for k in labels]
        depth = [np.kron(PALETTE_DEPTH[k], np.ones((14, 14))) for k in labels]
        video = trajectories.video_name("scene", "R2R", e)
        records.append(trajectories.write_episode(str(folder), e, video, rgb, [-1, 1, 1, 2, 3, 0], ["go"], depth))
    trajectories.write_annotations(str(folder), records)


def test_patch_targets_are_the_mean_log_depth_of_each_patch():
    depth = np.random.default_rng(0).uniform(0.05, 12.0, size=(28, 28))
    expected = [np.mean(np.log(np.clip(depth[i * 14:(i + 1) * 14, j * 14:(j + 1) * 14], 0.1, 10.0)))
                for i in range(2) for j in range(2)]
    np.testing.assert_allclose(pretrain_vision.patch_targets(depth, 14), expected, rtol=1e-6)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    _write_folder(root / "trajectories", episodes=12, seed=0)
    _write_folder(root / "val_trajectories", episodes=4, seed=1)
    write_tokenizer(root / "tokenizer")
    out = root / "model"
    assert pretrain_vision.main(["--data", str(root), "--out", str(out), "--size", "small", "--steps", "150",
                                 "--batch", "16", "--seed", "3"]) == 0
    return out


def test_the_tower_learns_depth_on_held_out_frames(pretrained):
    report = json.loads((pretrained / "pretrain.json").read_text())
    assert report["train_frames"] == 72 and report["val_frames"] == 24
    assert report["val_r2"] > 0.95, report
    log_depth = np.log(PALETTE_DEPTH)
    assert report["target_mean"] == pytest.approx(np.mean(log_depth), abs=0.15)
    # three colours and a bias: a linear read-out of the mean RGB fits them too
    assert report["rgb_ridge_val_r2"] > 0.95, report


def test_only_the_tower_differs_from_the_trainers_initialisation(pretrained):
    model_cfg, params = load_pretrained(str(pretrained), "float32")
    random = host_init_params(model_cfg, 3, "float32")  # --seed 3 is train.seed
    for group in params:
        same = all(np.array_equal(a, b) for a, b in zip(_leaves(params[group]), _leaves(random[group])))
        assert same == (group != "vision"), group
    assert (pretrained / "tokenizer.json").exists()


def test_refuses_to_overwrite_a_model(pretrained):
    with pytest.raises(SystemExit, match="already holds a model"):
        pretrain_vision.main(["--data", str(pretrained.parent), "--out", str(pretrained)])


def _leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]
