"""Shared fixtures of the train tests: a tiny config, a trajectory folder in the release format (real JPEG
frames, annotations.json) and a tiny tokenizer."""

from __future__ import annotations

import os

import numpy as np

from streamvln_jax import testing
from streamvln_jax.data import trajectories
from streamvln_jax.text.tokenizer import build_tiny_tokenizer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = str(testing.TINY_CONFIG)
GOAL_INSTRUCTIONS = ["walk to the red door and stop", "turn left at the green wall", "go forward past the blue box"]

# Short windows keep the batches small: 8 steps (2 turns), 2 memory frames, 4 frame slots, 256 tokens.
SMALL_WINDOWS = ["data.num_frames=8", "agent.memory_frames=2", "data.max_frames_per_sample=4",
                 "data.length_buckets=[256]", "data.augment=false"]


def small_window_config(*overrides: str):
    return testing.tiny_config(*SMALL_WINDOWS, *overrides)


def write_action_coded_dataset(root, episodes: int = 4, length: int = 12, seed: int = 0) -> str:
    """A trajectory folder: every episode turns toward a coloured goal, with JPEG frames that encode the action."""
    rng = np.random.default_rng(seed)
    records = []
    for e in range(episodes):
        actions = [-1] + [int(a) for a in rng.integers(1, 4, size=length - 1)]
        colours = np.array([[200, 50, 50], [50, 200, 50], [50, 50, 200], [200, 200, 50]])
        next_actions = actions[1:] + [0]
        frames = [np.clip(colours[a] + rng.integers(-20, 20, size=(112, 112, 3)), 0, 255).astype(np.uint8)
                  for a in next_actions]
        video = trajectories.video_name("scene", "R2R", e)
        records.append(trajectories.write_episode(str(root), e, video, frames, actions, [GOAL_INSTRUCTIONS[e % 3]]))
    trajectories.write_annotations(str(root), records)
    return str(root)


def write_tokenizer(path, vocab_size: int = 1024) -> str:
    build_tiny_tokenizer(GOAL_INSTRUCTIONS, vocab_size=vocab_size, out_dir=path)
    return str(path)
