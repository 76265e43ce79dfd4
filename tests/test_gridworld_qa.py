"""GridWorld-QA: the answers follow the scene geometry and the clip, the files are the LLaVA-Video-178K layout and
they train through the same `llava_video` reader; quickstart --cotrain wires the QA into the mixture."""

import argparse
import functools
import json
import os

import numpy as np
import pytest
from multihost_helpers import gridworld_data

from streamvln_jax import quickstart
from streamvln_jax.data import pipeline, trajectories, video, windows
from streamvln_jax.eval import gridworld_qa
from streamvln_jax.sim import geometry
from streamvln_jax.sim.scene import COLOURS, generate_scene, world_to_cell
from streamvln_jax.testing import tiny_config
from streamvln_jax.text.tokenizer import load_tokenizer


@functools.lru_cache(maxsize=1)
def _base_scene():
    return generate_scene(0)


def _open_scene(objects, wall_z=None):
    """A generated scene emptied to open floor, with box objects {(x, z): colour index} of 0.4 m and optionally
    a wall along z = wall_z."""
    scene = _base_scene()
    height = np.zeros_like(np.asarray(scene.height))
    object_ids = np.full_like(np.asarray(scene.object_ids), -1)
    boxes = np.zeros_like(np.asarray(scene.object_boxes))
    category = np.full_like(np.asarray(scene.object_category), -1)
    colour = np.zeros_like(np.asarray(scene.object_colour))
    for k, ((x, z), c) in enumerate(objects.items()):
        boxes[k] = (x - 0.2, z - 0.2, x + 0.2, z + 0.2)
        category[k], colour[k] = 0, c
        (i0, j0), (i1, j1) = world_to_cell(scene, [[x - 0.2, z - 0.2], [x + 0.2, z + 0.2]])
        object_ids[i0:i1, j0:j1], height[i0:i1, j0:j1] = k, 0.8
    if wall_z is not None:
        _, j = world_to_cell(scene, [0.0, wall_z])
        height[:, j] = float(scene.ceiling)
    return scene._replace(height=height, object_ids=object_ids, object_boxes=boxes, object_category=category,
                          object_colour=colour)


def _pose(x, z, yaw):
    return np.asarray(geometry.camera_to_world(np.array([x, 0.0, z], np.float32), np.float32(yaw), 1.25))


def test_objects_are_seen_inside_the_field_of_view_within_range_and_not_through_walls():
    # camera at the origin facing -z (yaw 0): ahead (0,-2); behind (0,2); 45 degrees off (2,-2); far (0,-6)
    scene = _open_scene({(0.0, -2.0): 0, (0.0, 2.0): 1, (2.0, -2.0): 2, (0.0, -6.0): 3})
    assert gridworld_qa.seen_objects(scene, np.stack([_pose(0, 0, 0.0)]), 79.0) == [0]
    assert gridworld_qa.seen_objects(scene, np.stack([_pose(0, 0, 0.0)]), 100.0) == [0, 2]
    turned = np.stack([_pose(0, 0, 0.0), _pose(0, 0, np.pi)])  # then facing +z
    assert gridworld_qa.seen_objects(scene, turned, 79.0) == [0, 1]
    walled = _open_scene({(0.0, -2.0): 0, (0.0, 2.0): 1}, wall_z=-1.0)
    assert gridworld_qa.seen_objects(walled, turned, 79.0) == [1]
    answers = gridworld_qa.clip_answers(scene, turned, np.full((12, 12), 3.0), [1, 2, 2, 3, 1], 79.0)
    assert answers["objects"] == f"A {COLOURS[0]} sofa, a {COLOURS[1]} sofa." and answers["turns"] == "3 times."


def test_the_last_frame_answers_follow_its_depth():
    scene = _open_scene({})
    near_left_open = np.full((12, 12), 0.6)
    near_left_open[:, :4] = 4.0
    a = gridworld_qa.clip_answers(scene, np.stack([_pose(0, 0, 0)]), near_left_open, [1], 79.0)
    assert (a["objects"], a["wall"], a["open"], a["turns"]) == ("No furniture.", "Yes.", "Left.", "0 times.")
    far_right_open = np.full((12, 12), 2.0)
    far_right_open[:, 8:] = 5.0
    b = gridworld_qa.clip_answers(scene, np.stack([_pose(0, 0, 0)]), far_right_open, [2], 79.0)
    assert (b["wall"], b["open"], b["turns"]) == ("No.", "Right.", "1 time.")


@pytest.fixture(scope="module")
def qa_set(tmp_path_factory):
    data, tok = gridworld_data(tmp_path_factory)
    out = str(tmp_path_factory.mktemp("gridworld_qa"))
    scenes = os.path.join(os.path.dirname(data), "episodes", "scenes")
    count = gridworld_qa.write_gridworld_qa(data, scenes, out, clip_steps=16)
    return data, tok, out, count


def test_the_qa_files_are_the_llava_video_layout_and_decode_to_the_trajectory_frames(qa_set):
    data, _, out, count = qa_set
    records = json.load(open(os.path.join(out, gridworld_qa.ANNOTATIONS)))
    episodes = trajectories.load_trajectories([data], verify_frames=False).episodes
    assert count == len(records) == len(episodes)
    record, episode = records[0], episodes[0]
    assert set(record) == {"id", "data_source", "video", "conversations"}
    assert record["conversations"][0]["value"].startswith("<image>\n")
    assert [t["from"] for t in record["conversations"]] == ["human", "gpt"] * 4
    clip = video.decode_uniform(os.path.join(out, record["data_source"], record["video"]), 4, 112)
    want = np.linspace(0, min(16, len(episode.actions)) - 1, 4).astype(int)
    jpgs = np.stack([np.asarray(trajectories.load_frame(episode.frame_paths[t])) for t in want])
    # H.264 at its default quality against the JPEGs the collector wrote: mean absolute error in levels
    assert np.abs(clip.frames.astype(float) - jpgs).mean() < 6
    np.testing.assert_allclose(clip.times, want / gridworld_qa.FPS)


def test_quickstart_cotrain_trains_navigation_and_gridworld_qa_through_one_pipeline(qa_set):
    data, tok, out, _ = qa_set
    config = quickstart.cotrain_config(tiny_config(), [data], out)
    pipe = pipeline.make_train_pipeline(config, load_tokenizer(tok), [], 4, 0, 0, 1)
    assert pipe.source_names == ("nav", "gridworld_qa") and pipe.source_sizes[1] == len(os.listdir(
        os.path.join(out, gridworld_qa.DATA_SOURCE)))
    batch = next(b for b in iter(pipe.dataset) if 1 in b["source"])
    row = list(batch["source"]).index(1)
    assert batch["frame_mask"][row].sum() == quickstart.QA_FRAMES
    assert (batch["frame_roles"][row] == windows.ROLE_VIDEO).sum() == quickstart.QA_FRAMES


def test_quickstart_cotrain_adds_the_qa_stage_and_the_mixture(tmp_path, monkeypatch):
    calls = []
    for stage in ("_make_data", "_tokenizer", "_untrained", "_collect"):
        monkeypatch.setattr(quickstart, stage, lambda *a, **k: None)
    monkeypatch.setattr(quickstart, "_episodes", lambda d: (["train episode"], ["val episode"]))
    monkeypatch.setattr(quickstart, "_make_qa", lambda traj, scenes, out, config: calls.append(("qa", traj, out)))
    monkeypatch.setattr(quickstart, "_train", lambda config, folders, out, tok, qa: calls.append(("train", folders, qa)))
    row = dict(distance_to_goal=1.0, success=0.5, oracle_success=0.5, spl=0.5, ndtw=0.5, episodes=1)
    monkeypatch.setattr(quickstart, "_evaluate", lambda *a: [{"policy": "trained model", **row}])
    args = argparse.Namespace(out=str(tmp_path), size="small", config=None, seed=0, overrides=[], cotrain=True,
                              noise=0.0)
    assert quickstart.run(args) == 0
    qa_dir, traj = str(tmp_path / "gridworld_qa"), str(tmp_path / "trajectories")
    assert calls == [("qa", traj, qa_dir), ("train", [traj], qa_dir)]
    assert json.loads((tmp_path / "quickstart.json").read_text())["cotrain"] is True
