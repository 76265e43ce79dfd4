"""Trajectory folders: bad data skipped, counted and named once; unusable folders refused; depth and poses."""

import json
import logging
import os

import numpy as np
import pytest
from data_helpers import solid_frames, write_flat_colour_dataset

from streamvln_jax.data import trajectories as tr
from streamvln_jax.errors import UserError


def _bad_dataset(root):
    """Episode 0 is good; each other episode has one defect."""
    records = write_flat_colour_dataset(root, [6, 6, 6, 6, 6, 6, 6])
    rgb = lambda e: os.path.join(root, records[e]["video"], "rgb")  # noqa: E731
    os.remove(os.path.join(rgb(1), "004.jpg"))  # a missing frame -> frames != actions
    with open(os.path.join(rgb(2), "002.jpg"), "wb") as f:  # an unreadable frame
        f.write(b"not a jpeg")
    records[3]["actions"].append(1)  # one action too many
    records[4]["actions"][3] = 5  # an action id outside 0..3
    records[5]["actions"][0] = 1  # the dummy -1 is missing
    del records[6]["video"]  # a malformed record
    tr.write_annotations(str(root), records)
    return records


def test_bad_episodes_are_skipped_counted_and_named_once(tmp_path, caplog):
    records = _bad_dataset(tmp_path)
    with caplog.at_level(logging.WARNING, logger="streamvln_jax.data.trajectories"):
        data = tr.load_trajectories([str(tmp_path)])
    assert [e.record_id for e in data.episodes] == [0]
    assert data.skipped == {"frame count mismatch": 2, "unreadable frame": 1, "bad action": 2, "malformed record": 1}
    assert data.num_skipped == 6
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 6
    for rid in range(1, 7):
        assert sum(f"id={rid}:" in m for m in messages) == 1, rid
    assert any("actions[3] = 5 is outside 0..3" in m for m in messages)
    assert any("002.jpg" in m for m in messages)
    assert data.episodes[0].frame_paths[0].endswith(os.path.join(records[0]["video"], "rgb", "001.jpg"))


def test_several_folders_are_mixed(tmp_path):
    write_flat_colour_dataset(tmp_path / "R2R", [5, 9])
    write_flat_colour_dataset(tmp_path / "RxR", [7], scene="other")
    data = tr.load_trajectories([str(tmp_path / "R2R"), str(tmp_path / "RxR")])
    assert [(os.path.basename(e.folder), len(e.actions)) for e in data.episodes] == [("R2R", 5), ("R2R", 9), ("RxR", 7)]


def test_unusable_folders_are_refused_with_the_path(tmp_path):
    with pytest.raises(UserError, match="not found"):
        tr.load_trajectories([str(tmp_path / "nope")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=r"empty.*annotations.json: missing"):
        tr.load_trajectories([str(tmp_path / "empty")])
    (tmp_path / "zero").mkdir()
    (tmp_path / "zero" / "annotations.json").write_text("[]")
    with pytest.raises(UserError, match="holds no episodes"):
        tr.load_trajectories([str(tmp_path / "zero")])
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "annotations.json").write_text("[{")
    with pytest.raises(UserError, match="broken.*unreadable"):
        tr.load_trajectories([str(tmp_path / "broken")])
    (tmp_path / "dict").mkdir()
    (tmp_path / "dict" / "annotations.json").write_text(json.dumps({"id": 1}))
    with pytest.raises(UserError, match="must be a list"):
        tr.load_trajectories([str(tmp_path / "dict")])
    with pytest.raises(UserError, match="no dataset folders"):
        tr.load_trajectories([])


def test_a_folder_of_only_bad_episodes_is_refused(tmp_path):
    records = write_flat_colour_dataset(tmp_path, [5])
    records[0]["actions"][1] = 9
    tr.write_annotations(str(tmp_path), records)
    with pytest.raises(UserError, match="no usable episodes.*bad action"):
        tr.load_trajectories([str(tmp_path)])


def test_string_instruction_is_wrapped_and_frames_sort_numerically(tmp_path):
    rec = tr.write_episode(str(tmp_path), 3, "images/s_R2R_000003", solid_frames(4), [-1, 1, 1, 0], ["Go."])
    rec["instructions"] = "Go to the sofa."
    tr.write_annotations(str(tmp_path), [rec])
    ep = tr.load_trajectories([str(tmp_path)]).episodes[0]
    assert ep.instructions == ("Go to the sofa.",)
    assert [os.path.basename(p) for p in ep.frame_paths] == ["001.jpg", "002.jpg", "003.jpg", "004.jpg"]
    assert tr._frame_sort_key("1000.jpg") > tr._frame_sort_key("999.jpg")


def test_depth_and_poses_round_trip(tmp_path):
    depth = [np.random.default_rng(k).uniform(0, 10, size=(24, 32)) for k in range(4)]
    poses = np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))
    poses[:, 0, 3] = np.arange(4) * 0.25
    rec = tr.write_episode(str(tmp_path), 0, "images/s_R2R_000000", solid_frames(4), [-1, 1, 1, 1], ["Go."], depth_m=depth, poses=poses)
    tr.write_annotations(str(tmp_path), [rec])
    ep = tr.load_trajectories([str(tmp_path)]).episodes[0]
    got = tr.load_depth(ep)
    assert got.shape == (4, 24, 32) and got.dtype == np.float32
    np.testing.assert_allclose(got, np.stack(depth), atol=0.5e-3 + 1e-6)  # millimetre quantisation
    np.testing.assert_array_equal(tr.load_poses(ep), poses)


def test_depth_count_mismatch_is_bad_data(tmp_path):
    depth = [np.ones((24, 32)) for _ in range(3)]
    rec = tr.write_episode(str(tmp_path), 0, "images/s_R2R_000000", solid_frames(4), [-1, 1, 1, 1], ["Go."], depth_m=depth)
    good = tr.write_episode(str(tmp_path), 1, "images/s_R2R_000001", solid_frames(4), [-1, 1, 1, 1], ["Go."])
    tr.write_annotations(str(tmp_path), [rec, good])
    data = tr.load_trajectories([str(tmp_path)])
    assert [e.record_id for e in data.episodes] == [1] and data.skipped == {"frame count mismatch": 1}
