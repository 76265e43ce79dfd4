"""Window samples (docs/streamvln_facts.md, "Training windows"), placeholder expansion and fixed-shape collation.

A window sample is (episode, instruction, start). Its frames are, in this order
(docs/streamvln_facts.md, "Quirks of the official code": the fixed upstream order, history first): the memory frames {0,
s/M, ..., (M-1)s/M} (only when start s > 0), then the turn frames s, s+A, s+2A, ... (A = actions per turn). Turn k is
answered with the shifted actions [s+kA, s+kA+A).

Host-side expansion: every IMAGE_PLACEHOLDER becomes tokens_per_frame slots and the MEMORY_PLACEHOLDER
memory_frames * tokens_per_frame slots; `visual_index` maps each slot to a row of the sample's flattened visual
tokens [F * tokens_per_frame] (frame-major, frames in the order above) and is -1 for text, so the device
splices visual features with one gather.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from streamvln_jax.errors import UserError
from streamvln_jax.text.dialogue import IGNORE_INDEX, IMAGE_PLACEHOLDER, MEMORY_PLACEHOLDER

MIN_RAW_ACTIONS = 4  # docs/streamvln_facts.md, "Training windows": episodes with fewer raw actions are skipped

# What each frame of a sample is (batch key "frame_roles", -1 on padding slots). Host-side bookkeeping: the model
# encodes every frame slot alike (docs/streamvln_facts.md, "Co-training data").
ROLE_CURRENT, ROLE_MEMORY, ROLE_VIDEO, ROLE_IMAGE = 0, 1, 2, 3
ROLE_NAMES = ("current", "memory", "video", "image")


@dataclass(frozen=True)
class WindowGeometry:
    """The sizes a window sample depends on (from DataConfig, AgentConfig and ModelConfig)."""

    num_frames: int = 32  # steps per window
    actions_per_turn: int = 4
    memory_frames: int = 8
    tokens_per_frame: int = 196
    max_frames: int = 16  # frame slots per sample
    image_size: int = 384

    def __post_init__(self):
        if self.num_frames % self.actions_per_turn:
            raise UserError(f"data.num_frames={self.num_frames} must be a multiple of agent.actions_per_turn={self.actions_per_turn}")
        # With start = num_frames * w and M | num_frames the memory stride start/M is exact: always M frames.
        if self.num_frames % self.memory_frames:
            raise UserError(f"data.num_frames={self.num_frames} must be a multiple of agent.memory_frames={self.memory_frames}")
        if self.max_frames < self.memory_frames + self.turns_per_window:
            raise UserError(
                f"data.max_frames_per_sample={self.max_frames} is below memory_frames + turns "
                f"({self.memory_frames} + {self.turns_per_window})"
            )

    @property
    def turns_per_window(self) -> int:
        return self.num_frames // self.actions_per_turn


class WindowSpec(NamedTuple):
    episode: int  # index into the episode list
    instruction: int
    start: int


class WindowPlan(NamedTuple):
    memory_frames: tuple[int, ...]  # frame (step) indices, chronological
    turn_frames: tuple[int, ...]
    turn_actions: tuple[tuple[int, ...], ...]

    @property
    def frames(self) -> tuple[int, ...]:
        # docs/streamvln_facts.md, "Quirks of the official code": history first
        return self.memory_frames + self.turn_frames


def window_starts(num_raw_actions: int, num_frames: int) -> list[int]:
    """Starts 0, W, ..., (L // W) W, without the empty window at L = kW; none below 4 raw actions
    (docs/streamvln_facts.md, "Training windows")."""
    if num_raw_actions < MIN_RAW_ACTIONS:
        return []
    return [n * num_frames for n in range(num_raw_actions // num_frames + 1) if n * num_frames != num_raw_actions]


def window_specs(episode_actions: Sequence[Sequence[int]], episode_instructions: Sequence[int], num_frames: int) -> list[WindowSpec]:
    """All samples: for every episode, every instruction, every window start."""
    specs = []
    for e, (actions, n_ins) in enumerate(zip(episode_actions, episode_instructions, strict=True)):
        for i in range(n_ins):
            specs += [WindowSpec(e, i, s) for s in window_starts(len(actions), num_frames)]
    return specs


def shifted_actions(raw_actions: Sequence[int]) -> list[int]:
    """Drop the dummy, append STOP: actions[t] is the action taken after observing frame t
    (docs/streamvln_facts.md, "Training windows")."""
    return [int(a) for a in raw_actions[1:]] + [0]


def plan_window(raw_actions: Sequence[int], start: int, geometry: WindowGeometry) -> WindowPlan:
    length = len(raw_actions)
    if not 0 <= start < length:
        raise ValueError(f"window start {start} outside an episode of {length} steps")
    actions = shifted_actions(raw_actions)
    end = min(start + geometry.num_frames, length)
    step = geometry.actions_per_turn
    turn_frames = tuple(range(start, end, step))
    turn_actions = tuple(tuple(actions[t : min(t + step, end)]) for t in turn_frames)
    memory: tuple[int, ...] = ()
    if start > 0:
        stride = max(start // geometry.memory_frames, 1)
        memory = tuple(range(0, start, stride))
    return WindowPlan(memory, turn_frames, turn_actions)


class ExpandedTokens(NamedTuple):
    input_ids: np.ndarray  # int32 [n], placeholder slots hold pad_id
    labels: np.ndarray  # int32 [n]
    visual_index: np.ndarray  # int32 [n], -1 for text


def expanded_length(num_text_and_placeholders: int, num_images: int, num_memory: int, tokens_per_frame: int) -> int:
    placeholders = num_images + (1 if num_memory else 0)
    return num_text_and_placeholders - placeholders + (num_images + num_memory) * tokens_per_frame


def expand_placeholders(
    input_ids: Sequence[int], labels: Sequence[int], num_memory: int, num_images: int, tokens_per_frame: int, pad_id: int
) -> ExpandedTokens:
    """Reserve visual slots: the k-th <image> takes frame num_memory + k, <memory> takes frames 0..num_memory-1."""
    ids, labels = np.asarray(input_ids, dtype=np.int64), np.asarray(labels, dtype=np.int64)
    if len(labels) != len(ids):
        raise ValueError(f"{len(ids)} tokens but {len(labels)} labels")
    is_image, is_memory = ids == IMAGE_PLACEHOLDER, ids == MEMORY_PLACEHOLDER
    n_img, n_mem = int(is_image.sum()), int(is_memory.sum())
    if n_img != num_images or n_mem != (1 if num_memory else 0):
        raise ValueError(f"found {n_img} <image> and {n_mem} <memory> placeholders for {num_images} images, {num_memory} memory frames")
    width = np.where(is_image, tokens_per_frame, np.where(is_memory, num_memory * tokens_per_frame, 1))
    starts = np.cumsum(width) - width  # where each input token's span begins in the expanded sequence
    total = int(width.sum())
    # docs/streamvln_facts.md, "Dialogue template and labels": inserted positions are unsupervised
    out_ids = np.full(total, pad_id, np.int32)
    out_labels = np.full(total, IGNORE_INDEX, np.int32)
    out_visual = np.full(total, -1, np.int32)
    text = ~(is_image | is_memory)
    out_ids[starts[text]] = ids[text]
    out_labels[starts[text]] = labels[text]
    slots = np.arange(tokens_per_frame)
    image_rows = (num_memory + np.arange(n_img))[:, None] * tokens_per_frame + slots
    out_visual[(starts[is_image][:, None] + slots).ravel()] = image_rows.ravel()
    if n_mem:
        first = int(starts[is_memory][0])
        out_visual[first:first + num_memory * tokens_per_frame] = np.arange(num_memory * tokens_per_frame)
    return ExpandedTokens(out_ids, out_labels, out_visual)


def pick_bucket(length: int, buckets: Sequence[int]) -> int | None:
    """The smallest bucket that holds `length` tokens, or None."""
    fitting = [b for b in sorted(buckets) if b >= length]
    return fitting[0] if fitting else None


def collate(samples: Sequence[dict], buckets: Sequence[int], max_frames: int | Sequence[int], image_size: int,
            pad_id: int) -> dict:
    """Fixed-shape batch of samples of any source (the sample contract: input_ids, labels, visual_index, frames
    [F,S,S,3], frame_roles [F], sample_id [3], source). Every sample is padded to the smallest token bucket that
    fits the batch's longest sample, and to the smallest frame-slot bucket (`max_frames`: one count or several)
    that fits its most frames (frame_mask marks the real ones)."""
    longest = max(len(s["input_ids"]) for s in samples)
    t = pick_bucket(longest, buckets)
    if t is None:
        raise ValueError(f"a sample of {longest} tokens exceeds the largest bucket {max(buckets)}")
    most = max(len(s["frames"]) for s in samples)
    slots = pick_bucket(most, (max_frames,) if isinstance(max_frames, int) else max_frames)
    if slots is None:
        raise ValueError(f"a sample of {most} frames exceeds the frame slots {max_frames}")
    b = len(samples)
    batch = {
        "input_ids": np.full((b, t), pad_id, np.int32),
        "labels": np.full((b, t), IGNORE_INDEX, np.int32),
        "attention_mask": np.zeros((b, t), bool),
        "positions": np.zeros((b, t), np.int32),
        "visual_index": np.full((b, t), -1, np.int32),
        "frames": np.zeros((b, slots, image_size, image_size, 3), np.uint8),
        "frame_mask": np.zeros((b, slots), bool),
        "frame_roles": np.full((b, slots), -1, np.int8),  # host-side bookkeeping, like the next two
        "sample_ids": np.zeros((b, 3), np.int32),  # the source's own ids, e.g. (episode, instruction, start)
        "source": np.zeros((b,), np.int32),  # index of the sample's source in the mixture
    }
    for row, s in enumerate(samples):
        n, f = len(s["input_ids"]), len(s["frames"])
        batch["input_ids"][row, :n] = s["input_ids"]
        batch["labels"][row, :n] = s["labels"]
        batch["attention_mask"][row, :n] = True
        # docs/streamvln_facts.md, "Dialogue template and labels": arange over real tokens, 0 on padding
        batch["positions"][row, :n] = np.arange(n)
        batch["visual_index"][row, :n] = s["visual_index"]
        batch["frames"][row, :f] = s["frames"]
        batch["frame_mask"][row, :f] = True
        batch["frame_roles"][row, :f] = s["frame_roles"]
        batch["sample_ids"][row] = s["sample_id"]
        batch["source"][row] = s.get("source", 0)  # samples built outside a mixture are its only source
    return batch
