"""Noise-injected oracle collection (collect(noise=P), DART-style): some chunks execute one random action four
times, the expert labels every step, and the trajectory still ends at the goal with the expert's STOP."""

import math

import numpy as np
import pytest

from eval_helpers import all_episodes, scenes_dir, tiny_config
from streamvln_jax.data import trajectories
from streamvln_jax.errors import UserError
from streamvln_jax.eval.collect import collect


def executed_actions(poses: np.ndarray) -> np.ndarray:
    """The action executed at each step t -> t+1, read from the camera poses: 2 LEFT (+15 deg), 3 RIGHT, 1 a
    forward move, 0 no motion (a FORWARD blocked by a wall)."""
    yaw = np.arctan2(-poses[:, 0, 2], -poses[:, 2, 2])  # the optical axis is (-sin yaw, 0, -cos yaw)
    dyaw = np.degrees(np.angle(np.exp(1j * np.diff(yaw))))
    moved = np.linalg.norm(np.diff(poses[:, [0, 2], 3], axis=0), axis=-1) > 1e-3
    return np.where(dyaw > 7.5, 2, np.where(dyaw < -7.5, 3, np.where(moved, 1, 0)))


def test_noise_chunks_execute_a_random_action_and_keep_expert_labels(tmp_path):
    episode = all_episodes()[0]
    config = tiny_config()
    stats = collect([episode], scenes_dir(), str(tmp_path), config, "oracle", beta=1.0, seed=3, progress=False,
                    noise=0.5)
    assert stats.written == 1 and stats.noise_chunks > 0 and stats.policy_chunks == 0
    stored = trajectories.load_trajectories([str(tmp_path)]).episodes[0]
    labels = np.asarray(stored.actions[1:])  # the expert's action at frames 0 .. L-2 (the final STOP unstored)
    executed = executed_actions(trajectories.load_poses(stored))
    assert len(executed) == len(labels)
    # Where the two differ (a blocked FORWARD aside) the step lies in a chunk that repeated one action 4 times.
    differs = [t for t in range(len(labels)) if executed[t] != labels[t] and not (executed[t] == 0 and labels[t] == 1)]
    assert differs, "no chunk deviated from the expert"
    for t in differs:
        start = t - t % 4
        chunk = executed[start:start + 4]
        assert len(set(chunk.tolist()) - {0}) == 1, (t, chunk)
    # The expert recovered: the last camera position is at the goal (its STOP radius is 0.25 m at the last point).
    goal = np.asarray(episode.goal_position)
    final = trajectories.load_poses(stored)[-1][:3, 3]
    assert math.dist(final[[0, 2]], goal[[0, 2]]) < 1.0


def test_noise_is_part_of_the_collection_settings(tmp_path):
    episodes = all_episodes()[:1]
    collect(episodes, scenes_dir(), str(tmp_path), tiny_config(), "oracle", beta=1.0, seed=0, progress=False,
            noise=0.25)
    with pytest.raises(UserError, match="noise"):  # a rerun with another noise would mix two data sets
        collect(episodes, scenes_dir(), str(tmp_path), tiny_config(), "oracle", beta=1.0, progress=False, noise=0.5)
    with pytest.raises(UserError, match="--noise"):
        collect(episodes, scenes_dir(), str(tmp_path / "bad"), tiny_config(), "oracle", beta=1.0, noise=1.5)
