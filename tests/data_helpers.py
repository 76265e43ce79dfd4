"""Shared fixtures for the text/data tests (no tests here): a tiny tokenizer, tiny configs, datasets on disk."""

from __future__ import annotations

import functools

import numpy as np

from streamvln_jax import testing
from streamvln_jax.data import trajectories
from streamvln_jax.text.tokenizer import build_tiny_tokenizer

INSTRUCTIONS = (
    "Go past the red chair and stop at the door.",
    "Walk down the hall, turn left into the kitchen.",
    "Exit the bedroom and wait by the stairs.",
)

# 8-step windows of 2 turns x 4 actions, 4 memory frames; 56 px frames -> 4x4 patches -> 2x2 pooled = 4 tokens.
TINY_OVERRIDES = (
    "data.num_frames=8",
    "agent.memory_frames=4",
    "agent.actions_per_turn=4",
    "data.max_frames_per_sample=6",
    "model.vision.image_size=56",
    "model.vision.patch_size=14",
    "data.length_buckets=[256,512]",
)


@functools.lru_cache(maxsize=1)
def tiny_tokenizer():
    return build_tiny_tokenizer(INSTRUCTIONS, vocab_size=600)


def small_frame_config(*overrides: str):
    """The one tiny config (streamvln_jax.testing) with the short windows and small frames above."""
    return testing.tiny_config(*TINY_OVERRIDES, *overrides)


def solid_frames(num: int, height: int = 24, width: int = 32, seed: int = 0) -> list[np.ndarray]:
    """Frames of one distinct flat colour each (JPEG keeps flat colours to within a few levels)."""
    colours = np.random.default_rng(seed).integers(0, 256, size=(num, 3))
    return [np.broadcast_to(c.astype(np.uint8), (height, width, 3)).copy() for c in colours]


def write_flat_colour_dataset(root, episode_lengths, seed: int = 0, instructions_per_episode: int = 1,
                              scene: str = "scene"):
    """A folder in the release format: one episode per raw length, random actions in 1..3, flat-colour JPEGs."""
    rng = np.random.default_rng(seed)
    records = []
    for e, length in enumerate(episode_lengths):
        actions = [-1] + rng.integers(1, 4, size=length - 1).tolist()
        video = trajectories.video_name(scene, "R2R", e)
        ins = [INSTRUCTIONS[(e + k) % len(INSTRUCTIONS)] for k in range(instructions_per_episode)]
        records.append(trajectories.write_episode(str(root), e, video, solid_frames(length, seed=seed + e), actions, ins))
    trajectories.write_annotations(str(root), records)
    return records
