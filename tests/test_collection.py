"""Collection: oracle trajectories replay to the goal; a DAgger collection with a tiny random checkpoint is in the
StreamVLN format (frames, depth, poses) and trains for a few steps through the data pipeline and the trainer.
Collection loses nothing: a run killed (SIGKILL) while writing a trajectory resumes to exactly the folder an
uninterrupted run writes, a rerun extends a folder without rewriting it, and what cannot be resumed safely is
a UserError."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from eval_helpers import all_episodes, checkpoint, dataset, scenes_dir, tiny_config
from streamvln_jax.data import trajectories
from streamvln_jax.collection.collect import collect
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.testing import ONE_LAYER

SMALL_WINDOWS = ["data.num_frames=8", "agent.memory_frames=2", "data.max_frames_per_sample=4",
                 "data.length_buckets=[256]", "data.augment=false"]


@pytest.fixture(scope="module")
def oracle_data(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("collect_oracle"))
    episodes = all_episodes()[:2]
    stats = collect(episodes, scenes_dir(), out, tiny_config(), "oracle", beta=1.0, progress=False)
    return out, episodes, stats


def test_oracle_trajectories_replay_to_the_goal(oracle_data):
    """Stored actions = [-1, a_0 .. a_{L-2}], the final STOP not stored (docs/streamvln_facts.md, "Trajectory data")."""
    out, episodes, stats = oracle_data
    assert stats.written == 2 and stats.policy_turns == 0
    data = trajectories.load_trajectories([out])
    env = GridEnv(episodes, scenes_dir(), tiny_config().sim)
    for episode, stored in zip(episodes, data.episodes):
        assert stored.actions[0] == -1 and all(a in (1, 2, 3) for a in stored.actions[1:])
        assert len(stored.frame_paths) == len(stored.actions) == len(stored.depth_paths)
        env.reset(episode)
        for action in list(stored.actions[1:]) + [0]:
            env.step(action)
        metrics = env.get_metrics()
        assert metrics["success"] == 1.0 and metrics["distance_to_goal"] < 1.0


def test_frames_depth_and_poses(oracle_data):
    out, episodes, _ = oracle_data
    stored = trajectories.load_trajectories([out]).episodes[0]
    config = tiny_config()
    rgb = np.asarray(trajectories.load_frame(stored.frame_paths[0]))
    assert rgb.shape == (config.sim.height, config.sim.width, 3)
    env = GridEnv(episodes, scenes_dir(), config.sim)
    obs = env.reset(episodes[0])
    depth = trajectories.load_depth(stored)
    np.testing.assert_allclose(depth[0], obs["depth"][..., 0] * config.sim.max_depth, atol=0.0006)  # mm rounding
    poses = trajectories.load_poses(stored)
    yaw = 2 * math.atan2(episodes[0].start_rotation[1], episodes[0].start_rotation[3])
    centre = np.asarray(episodes[0].start_position) + [0.0, config.sim.camera_height, 0.0]
    np.testing.assert_allclose(poses[0][:3, 3], centre, atol=1e-5)
    np.testing.assert_allclose(poses[0][:3, 2], [-math.sin(yaw), 0.0, -math.cos(yaw)], atol=1e-5)  # optical axis
    np.testing.assert_allclose(poses[0][3], [0, 0, 0, 1])


def test_dagger_collection_trains_through_the_pipeline(tmp_path, oracle_data):
    from streamvln_jax.data.pipeline import make_train_pipeline
    from streamvln_jax.text.tokenizer import load_tokenizer
    from streamvln_jax.train.trainer import RunOptions, run_training

    out = str(tmp_path / "dagger")
    episodes = all_episodes()[:1]
    stats = collect(episodes, scenes_dir(), out, tiny_config(), checkpoint(True), beta=0.5, seed=1, progress=False)
    assert stats.written >= 1 and stats.policy_turns > 0 and stats.expert_turns > 0
    records = json.load(open(os.path.join(out, "annotations.json")))
    oracle_records = json.load(open(os.path.join(oracle_data[0], "annotations.json")))
    assert any(r["actions"] != o["actions"] for r, o in zip(records, oracle_records))  # the policy drove

    config = tiny_config(*SMALL_WINDOWS, "train.batch_size=2", "train.steps=3", "mesh.fsdp=1",
                         "train.checkpoint_every=100", "train.log_every=100", *ONE_LAYER)
    tokenizer = load_tokenizer(checkpoint(True))
    pipeline = make_train_pipeline(config, tokenizer, [out], batch_size=2, shard_index=0, shard_count=1)
    assert pipeline.num_windows >= 2 and not pipeline.episodes_skipped
    options = RunOptions(total_steps=3, progress=False, num_devices=1, save_final=False, async_checkpoints=False)
    result = run_training(config, lambda: iter(pipeline.dataset), tmp_path / "train", options, tokenizer)
    losses = [result.losses[s] for s in (1, 2, 3)]
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


def test_bad_beta_is_a_user_error(tmp_path):
    from streamvln_jax.errors import UserError

    with pytest.raises(UserError, match="--beta"):
        collect(all_episodes()[:1], scenes_dir(), str(tmp_path), tiny_config(), "oracle", beta=1.5)


# ---------------------------------------------------------------------------------------------- resumable

# Collects the first 2 episodes into argv[2] and SIGKILLs itself at the 5th frame file of the 2nd trajectory.
KILLED_RUN = """
import os, signal, sys
sys.path.insert(0, {tests!r})
import conftest  # the tests' JAX setup, so the frames equal the in-process run's
from PIL import Image
from streamvln_jax.data import trajectories
from streamvln_jax.collection.collect import collect
from streamvln_jax.testing import tiny_config
from streamvln_jax.vlnce.episodes import load_episodes

dataset, out = sys.argv[1], sys.argv[2]
episodes = [e for split in ("train", "val_unseen")
            for e in load_episodes(os.path.join(dataset, "episodes", split, split + ".json.gz"))][:2]
write_episode, save, calls = trajectories.write_episode, Image.Image.save, []

def save_or_die(image, *args, **kwargs):
    calls.append(1)
    if len(calls) == 5:
        os.kill(os.getpid(), signal.SIGKILL)
    return save(image, *args, **kwargs)

def write_then_die(*args, **kwargs):
    if write_episode.__dict__.setdefault("calls", 0) == 1:
        Image.Image.save = save_or_die
    write_episode.calls += 1
    return write_episode(*args, **kwargs)

trajectories.write_episode = write_then_die
collect(episodes, os.path.join(dataset, "scenes"), out, tiny_config(), "oracle", beta=1.0, progress=False)
"""


def tree(folder):
    """{relative path: bytes} of every file under folder (the collection log aside)."""
    files = {}
    for root, _, names in os.walk(folder):
        for name in names:
            path = os.path.join(root, name)
            if name != "collect_log.jsonl":
                with open(path, "rb") as f:
                    files[os.path.relpath(path, folder)] = f.read()
    return files


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A folder whose collection was SIGKILLed in the middle of the 2nd trajectory's frames."""
    out = str(tmp_path_factory.mktemp("collect_killed") / "out")
    tests = os.path.dirname(os.path.abspath(__file__))
    run = subprocess.run([sys.executable, "-c", KILLED_RUN.format(tests=tests), dataset(), out],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == -9, run.stderr[-3000:]
    return out


def test_a_killed_collection_resumes_to_the_uninterrupted_folder(killed, oracle_data):
    reference, episodes, _ = oracle_data
    with open(os.path.join(killed, "annotations.json")) as f:
        indexed = json.load(f)
    with open(os.path.join(reference, "annotations.json")) as f:
        whole = json.load(f)
    assert indexed == whole[:1]  # the finished trajectory was indexed at once
    partial = os.path.join(killed, ".collect_partial", whole[1]["video"], "rgb")
    assert len(os.listdir(partial)) == 4  # the kill left a half-written trajectory, unindexed
    assert not os.path.exists(os.path.join(killed, whole[1]["video"]))

    stats = collect(episodes, scenes_dir(), killed, tiny_config(), "oracle", beta=1.0, progress=False)
    assert (stats.written, stats.already_done) == (1, 1)
    assert tree(killed) == tree(reference)  # same index, same frames, depth and poses, no leftovers
    assert sorted(os.listdir(killed)) == ["annotations.json", "collect_log.jsonl", "images", "provenance.json"]
    assert trajectories.load_trajectories([killed]).num_skipped == 0

    again = collect(episodes, scenes_dir(), killed, tiny_config(), "oracle", beta=1.0, progress=False)
    assert (again.written, again.already_done) == (0, 2)  # a finished folder: nothing redone
    assert tree(killed) == tree(reference)


def test_a_rerun_extends_the_folder_and_never_rewrites_it(tmp_path, oracle_data):
    import shutil

    reference, episodes, _ = oracle_data
    out = str(tmp_path / "grow")
    shutil.copytree(reference, out)
    before = {p: os.stat(os.path.join(out, p)).st_mtime_ns for p in tree(out)}
    more = all_episodes()[:3]
    stats = collect(more, scenes_dir(), out, tiny_config(), "oracle", beta=1.0, progress=False)
    assert (stats.written, stats.already_done, stats.kept) == (1, 2, 0)
    with open(os.path.join(out, "annotations.json")) as f:
        records = json.load(f)
    with open(os.path.join(reference, "annotations.json")) as f:
        assert records[:2] == json.load(f)
    assert len(records) == 3 and records[2]["video"] not in {r["video"] for r in records[:2]}
    assert all(os.stat(os.path.join(out, p)).st_mtime_ns == t for p, t in before.items() if p != "annotations.json")

    from streamvln_jax.errors import UserError

    with pytest.raises(UserError, match=r"differs in settings\.sim\.max_steps \(500 there, 7 now\)"):
        collect(more, scenes_dir(), out, tiny_config("sim.max_steps=7"), "oracle", beta=1.0, progress=False)
    assert tree(out)["annotations.json"] == json.dumps(records, ensure_ascii=False).encode()


def test_a_folder_without_a_log_is_extended_and_unknown_videos_are_refused(tmp_path, oracle_data):
    import shutil

    from streamvln_jax.errors import UserError

    reference, episodes, _ = oracle_data
    with open(os.path.join(reference, "annotations.json")) as f:
        records = json.load(f)
    out = str(tmp_path / "old")  # as an older collector left it: annotations.json, no log
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns("collect_log.jsonl"))
    stats = collect(episodes, scenes_dir(), out, tiny_config(), "oracle", beta=1.0, progress=False)
    assert (stats.written, stats.kept) == (0, 2)
    assert tree(out) == tree(reference)

    foreign = str(tmp_path / "foreign")  # a video folder nothing indexes: someone else's, never overwritten
    os.makedirs(os.path.join(foreign, records[0]["video"]))
    with pytest.raises(UserError, match="refusing to overwrite"):
        collect(episodes, scenes_dir(), foreign, tiny_config(), "oracle", beta=1.0, progress=False)
    assert sorted(os.listdir(foreign)) == ["images", "provenance.json"]  # the claim, nothing else
    with open(os.path.join(foreign, "collect_log.jsonl"), "w"):
        pass  # a log that does not announce the folder does not make it ours either
    with pytest.raises(UserError, match="refusing to overwrite"):
        collect(episodes, scenes_dir(), foreign, tiny_config(), "oracle", beta=1.0, progress=False)


def test_a_torn_log_line_and_a_lagging_index_are_repaired(tmp_path, oracle_data):
    import shutil

    reference, episodes, _ = oracle_data
    out = str(tmp_path / "torn")
    shutil.copytree(reference, out)
    log = os.path.join(out, "collect_log.jsonl")
    with open(log) as f:
        lines = f.readlines()
    assert json.loads(lines[-2]).get("moving") and json.loads(lines[-1])["written"]
    with open(log, "w") as f:  # a kill mid-append of the last trajectory's line, after its frames moved in
        f.write("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    with open(os.path.join(out, "annotations.json"), "w") as f:
        f.write("[]")  # and an index that lags its log
    stats = collect(episodes, scenes_dir(), out, tiny_config(), "oracle", beta=1.0, progress=False)
    assert (stats.written, stats.already_done) == (1, 1)  # the moved-in, unlogged folder was replaced
    assert tree(out) == tree(reference)
    with open(log) as f:
        assert f.readlines() == lines[:-1] + lines[-2:]  # the torn line dropped, then moving + written again


def test_dagger_draws_do_not_depend_on_the_episodes_before(tmp_path):
    """What makes a resumed DAgger run equal an uninterrupted one: an episode's beta draws come from the seed and
    its id, not from the episodes collected before it in the same process."""
    first, second = all_episodes()[:2]
    alone, after = str(tmp_path / "alone"), str(tmp_path / "after")
    collect([first], scenes_dir(), alone, tiny_config(), checkpoint(True), beta=0.5, seed=3, progress=False)
    stats = collect([second, first], scenes_dir(), after, tiny_config(), checkpoint(True), beta=0.5, seed=3,
                    progress=False)
    assert stats.written == 2 and stats.policy_turns > 0 and stats.expert_turns > 0
    files = tree(after)
    video = json.load(open(os.path.join(alone, "annotations.json")))[0]["video"]
    assert {p: b for p, b in files.items() if p.startswith(video)} == {p: b for p, b in tree(alone).items()
                                                                         if p.startswith(video)}
    records = {r["video"]: r for r in json.load(open(os.path.join(after, "annotations.json")))}
    assert records[video] == json.load(open(os.path.join(alone, "annotations.json")))[0]


def test_the_quickstart_finishes_a_partial_folder_instead_of_reusing_it(tmp_path, oracle_data, capsys):
    """A folder holding one of two trajectories (what a killed quickstart leaves: annotations.json is written as
    trajectories finish) is completed by the quickstart's next run, not taken for a whole collection."""
    from streamvln_jax import quickstart

    reference, episodes, _ = oracle_data
    out = str(tmp_path / "partial")
    collect(episodes[:1], scenes_dir(), out, tiny_config(), "oracle", beta=1.0, progress=False)
    quickstart._collect(episodes, scenes_dir(), out, tiny_config())
    assert "wrote 1 trajectories" in capsys.readouterr().out
    assert tree(out) == tree(reference)
    quickstart._collect(episodes, scenes_dir(), out, tiny_config())
    assert "reusing" in capsys.readouterr().out
