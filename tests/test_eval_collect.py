"""Collection: oracle trajectories replay to the goal; a DAgger collection with a tiny random checkpoint is in the
StreamVLN format (frames, depth, poses) and trains for a few steps through the data pipeline and the trainer."""

import json
import math
import os

import numpy as np
import pytest

from eval_helpers import all_episodes, checkpoint, scenes_dir, tiny_config
from streamvln_jax.data import trajectories
from streamvln_jax.eval.collect import collect
from streamvln_jax.sim.gridenv import GridEnv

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
    assert stats.written == 2 and stats.policy_chunks == 0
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
    assert stats.written >= 1 and stats.policy_chunks > 0 and stats.expert_chunks > 0
    records = json.load(open(os.path.join(out, "annotations.json")))
    oracle_records = json.load(open(os.path.join(oracle_data[0], "annotations.json")))
    assert any(r["actions"] != o["actions"] for r, o in zip(records, oracle_records))  # the policy drove

    config = tiny_config(*SMALL_WINDOWS, "train.batch_size=2", "train.steps=3", "mesh.fsdp=1",
                         "train.checkpoint_every=100", "train.log_every=100")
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
