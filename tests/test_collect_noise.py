"""Noise-injected oracle collection (collect(noise=P), DART-style): unrecorded random perturbations before some
turns, every stored label the expert's action at its frame, and the trajectory still ends at the goal."""

import math

import numpy as np
import pytest

from eval_helpers import all_episodes, scenes_dir, tiny_config
from streamvln_jax.data import trajectories
from streamvln_jax.errors import UserError
from streamvln_jax.collection.collect import collect


def one_action_moves(poses: np.ndarray) -> np.ndarray:
    """The single action that explains each step t -> t+1 of the camera poses: 2 LEFT (+15 deg), 3 RIGHT, 1 FORWARD
    (a move of at most 0.25 m), 0 no motion (a blocked FORWARD), -1 anything else (several actions)."""
    yaw = np.arctan2(-poses[:, 0, 2], -poses[:, 2, 2])  # the optical axis is (-sin yaw, 0, -cos yaw)
    dyaw = np.degrees(np.angle(np.exp(1j * np.diff(yaw))))
    step = np.linalg.norm(np.diff(poses[:, [0, 2], 3], axis=0), axis=-1)
    still = step < 1e-3
    turn = lambda sign: still & (np.abs(dyaw - sign * 15.0) < 0.5)
    return np.select([turn(1), turn(-1), (np.abs(dyaw) < 0.5) & ~still & (step < 0.2501), still & (np.abs(dyaw) < 0.5)],
                     [2, 3, 1, 0], -1)


def test_perturbations_are_unrecorded_and_labels_stay_the_experts(tmp_path):
    episode = all_episodes()[0]
    stats = collect([episode], scenes_dir(), str(tmp_path), tiny_config(), "oracle", beta=1.0, seed=3,
                    progress=False, noise=0.5)
    assert stats.written == 1 and stats.perturbations > 0 and stats.policy_turns == 0
    stored = trajectories.load_trajectories([str(tmp_path)]).episodes[0]
    labels = np.asarray(stored.actions[1:])  # the expert's action at frames 0 .. L-2 (the final STOP unstored)
    poses = trajectories.load_poses(stored)
    moves = one_action_moves(poses)
    assert len(moves) == len(labels)
    inside = np.arange(len(labels)) % 4 != 3  # steps whose next frame is not a turn's first
    explained = (moves == labels) | ((moves == 0) & (labels == 1))
    assert explained[inside].all(), np.flatnonzero(~explained & inside)
    perturbed = np.flatnonzero(~explained)  # only before a turn, at most one per perturbation
    assert 0 < len(perturbed) <= stats.perturbations and (perturbed % 4 == 3).all()
    # The expert recovered: the last camera position is at the goal (its STOP radius is 0.25 m at the last point).
    assert math.dist(poses[-1][[0, 2], 3], np.asarray(episode.goal_position)[[0, 2]]) < 1.0


def test_noise_is_part_of_the_collection_settings(tmp_path):
    episodes = all_episodes()[:1]
    collect(episodes, scenes_dir(), str(tmp_path), tiny_config(), "oracle", beta=1.0, seed=0, progress=False,
            noise=0.25)
    with pytest.raises(UserError, match="noise"):  # a rerun with another noise would mix two data sets
        collect(episodes, scenes_dir(), str(tmp_path), tiny_config(), "oracle", beta=1.0, progress=False, noise=0.5)
    with pytest.raises(UserError, match="--noise"):
        collect(episodes, scenes_dir(), str(tmp_path / "bad"), tiny_config(), "oracle", beta=1.0, noise=1.5)
