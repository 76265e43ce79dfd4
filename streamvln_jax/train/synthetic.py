"""Synthetic windows in the data pipeline's batch format, for tests, benchmarks and `train --synthetic`.

A window is: a few text tokens, then per frame slot `tokens_per_frame` placeholder slots followed by one supervised
"action" token that names the frame's dominant colour (so the task is learnable only through the vision tower),
right-padded to a fixed length. A fixed pool of windows is visited in a seeded shuffled order, epoch by epoch; the
iterator state is one integer, checkpointed like grain's.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from streamvln_jax.config import Config
from streamvln_jax.text.dialogue import IGNORE_INDEX

PAD_ID = 0
NUM_CLASSES = 4  # like the four actions


def _window(config: Config, seq_len: int, frames: int, rng: np.random.Generator) -> dict:
    cfg = config.model
    tpf, size, vocab = cfg.tokens_per_frame, cfg.vision.image_size, cfg.llm.vocab_size
    used = int(rng.integers(1, frames + 1))
    prefix = int(rng.integers(2, 6))
    classes = rng.integers(0, NUM_CLASSES, size=frames)
    ids = np.full(seq_len, PAD_ID, np.int32)
    labels = np.full(seq_len, IGNORE_INDEX, np.int32)
    visual_index = np.full(seq_len, -1, np.int32)
    ids[:prefix] = rng.integers(NUM_CLASSES + 1, vocab, size=prefix)
    pos = prefix
    for f in range(used):
        visual_index[pos:pos + tpf] = np.arange(f * tpf, (f + 1) * tpf)
        pos += tpf
        ids[pos] = labels[pos] = 1 + classes[f]  # the "action" token follows its frame
        pos += 1
    if pos > seq_len:
        raise ValueError(f"synthetic window needs {pos} tokens but seq_len is {seq_len}")
    palette = np.array([[220, 40, 40], [40, 200, 40], [40, 40, 220], [220, 220, 40]], np.uint8)
    noise = rng.integers(0, 60, size=(frames, size, size, 3))
    images = np.clip(palette[classes][:, None, None, :].astype(np.int64) + noise - 30, 0, 255).astype(np.uint8)
    frame_mask = np.arange(frames) < used
    images[~frame_mask] = 0
    return {"input_ids": ids, "labels": labels, "attention_mask": np.arange(seq_len) < pos,
            "positions": np.arange(seq_len, dtype=np.int32), "visual_index": visual_index, "frames": images,
            "frame_mask": frame_mask}


def default_seq_len(config: Config, frames: int) -> int:
    return 8 + frames * (config.model.tokens_per_frame + 1)


class SyntheticWindows:
    """An iterator of numpy batches with `get_state()` / `set_state()` (a JSON-able dict), sharded by process."""

    def __init__(self, config: Config, batch_size: int, num_windows: int = 32, frames: int = 2,
                 seq_len: int | None = None, seed: int = 0, shard_index: int = 0, shard_count: int = 1):
        if batch_size % shard_count:
            raise ValueError(f"batch size {batch_size} does not divide by {shard_count} processes")
        seq_len = seq_len or default_seq_len(config, frames)
        rng = np.random.default_rng(seed)
        self.windows = [_window(config, seq_len, frames, rng) for _ in range(num_windows)]
        self.batch_size, self.seed = batch_size, seed
        self.shard_index, self.shard_count = shard_index, shard_count
        self.next_batch = 0

    def _order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng((self.seed, epoch)).permutation(len(self.windows))

    def global_rows(self, batch_number: int) -> list[int]:
        """Window indices of a global batch (the same on every process)."""
        rows = []
        start = batch_number * self.batch_size
        for i in range(start, start + self.batch_size):
            epoch, within = divmod(i, len(self.windows))
            rows.append(int(self._order(epoch)[within]))
        return rows

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        rows = self.global_rows(self.next_batch)
        per_process = self.batch_size // self.shard_count
        mine = rows[self.shard_index * per_process:(self.shard_index + 1) * per_process]
        self.next_batch += 1
        return {k: np.stack([self.windows[r][k] for r in mine]) for k in self.windows[0]}

    def get_state(self) -> bytes:
        # JSON bytes, like grain's DataLoader iterators, so grain's orbax handler saves it per process.
        return json.dumps({"next_batch": self.next_batch, "seed": self.seed}).encode()

    def set_state(self, state: bytes | dict) -> None:
        if isinstance(state, (bytes, str)):
            state = json.loads(state)
        if state.get("seed") != self.seed:
            raise ValueError(f"iterator state was saved with seed {state.get('seed')}, this run uses {self.seed}")
        self.next_batch = int(state["next_batch"])


def fingerprint(batch: dict) -> str:
    """A short hash of a batch's contents, to check that a resumed run sees the same batches."""
    h = hashlib.sha1()
    for key in sorted(batch):
        h.update(key.encode())
        h.update(np.ascontiguousarray(batch[key]).tobytes())
    return h.hexdigest()[:16]
