"""The training input pipeline (grain): window source -> global shuffle -> decode/tokenise -> shard -> batch.

    MapDataset.source(WindowSource)           random access over (episode, instruction, start) triples
      .shuffle(seed).repeat()                 a new global permutation every epoch (grain folds in the epoch)
      .random_map(WindowBuilder)              JPEG decode, augmentation, tokenisation; rng from (seed, global index)
      [shard_index::shard_count]              each JAX process takes every shard_count-th element (lazily)
      .to_iter_dataset().mp_prefetch(n)       n worker processes run everything above (0: in this process)
      .filter(skipped samples, counted)       runs in the main process, so the counts are complete
      .batch(collate)                         fixed shapes, see windows.collate

Batching: every batch is padded to the smallest length bucket that fits its longest sample (no grouping by
bucket). Grouping would need a stateful, buffered stage that makes resume and worker elasticity harder, and
StreamVLN windows span a narrow range (window 0 has no memory, the others ~1.6k tokens more), so at most
len(length_buckets) shapes are compiled and the padding cost is small. Everything up to the batch is a pure
function of the element index, so the iterator state (grain's get_state/set_state, saved with orbax through
grain.checkpoint.CheckpointSave) resumes exactly the batches an uninterrupted run would have seen.

Several processes: the stream is endless (.repeat()), every process draws one batch per step and has the same
number of batches per epoch (len // shard_count // batch_size), so no process runs out early and there is no
partial last batch. The builder's rng depends on the *global* element index, so process i's k-th sample is
global element i + k * shard_count with the same tokens and augmentation whatever the process count: the global
batch of step s is the same set of windows on 1 or N processes (rows in another order). The one shape chosen per
process, the length bucket, is agreed across processes by train/batches.AgreedShapes before the step (each
process pads its batch to the largest bucket any process needs); `pad_batch` does that padding.
"""

from __future__ import annotations

import collections
import functools
import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from streamvln_jax.data import image as image_ops
from streamvln_jax.data import trajectories, windows
from streamvln_jax.errors import UserError
from streamvln_jax.text import dialogue
from streamvln_jax.text.tokenizer import special_ids

log = logging.getLogger(__name__)

SKIPPED = "skipped"  # key of the marker a worker returns for a sample it could not build


class WindowSource:
    """grain random-access source over window samples; an element is int64 [3] (episode, instruction, start)."""

    def __init__(self, specs: Sequence[windows.WindowSpec]):
        self._specs = np.asarray(specs, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self._specs)

    def __getitem__(self, index: int) -> np.ndarray:
        return self._specs[index]


@dataclass
class WindowBuilder:
    """Builds one sample (numpy arrays of variable length) from a window spec; picklable for worker processes."""

    episodes: Sequence[trajectories.Episode]
    tokenizer: object
    geometry: windows.WindowGeometry
    max_tokens: int
    augment: bool = False
    unmask_special_in_user: bool = True

    def tokens(self, spec: windows.WindowSpec, phrase_indices: Sequence[int]) -> tuple[windows.ExpandedTokens, windows.WindowPlan]:
        episode = self.episodes[spec.episode]
        plan = windows.plan_window(episode.actions, spec.start, self.geometry)
        text = dialogue.encode_window_dialogue(
            self.tokenizer,
            episode.instructions[spec.instruction],
            plan.turn_actions,
            has_memory=bool(plan.memory_frames),
            phrase_indices=phrase_indices,
            unmask_special_in_user=self.unmask_special_in_user,
        )
        expanded = windows.expand_placeholders(
            text.input_ids,
            text.labels,
            num_memory=len(plan.memory_frames),
            num_images=len(plan.turn_frames),
            tokens_per_frame=self.geometry.tokens_per_frame,
            pad_id=special_ids(self.tokenizer).pad,
        )
        return expanded, plan

    def frame(self, path: str, rng: np.random.Generator | None) -> np.ndarray:
        img = trajectories.load_frame(path)
        if rng is not None:
            img = image_ops.augment_frame(img, rng)
        return image_ops.preprocess_rgb(img, self.geometry.image_size)

    def __call__(self, element: np.ndarray, rng: np.random.Generator) -> dict:
        spec = windows.WindowSpec(*(int(v) for v in element))
        episode = self.episodes[spec.episode]
        n_turns = len(range(spec.start, min(spec.start + self.geometry.num_frames, len(episode.actions)), self.geometry.actions_per_turn))
        # The official code draws each turn's conjunction with random.choice
        # (docs/streamvln_facts.md, "Dialogue template and labels"); here from the element's rng.
        phrases = rng.integers(0, len(dialogue.CONJUNCTIONS), size=n_turns).tolist()
        expanded, plan = self.tokens(spec, phrases)
        if len(expanded.input_ids) > self.max_tokens:
            return {SKIPPED: "too long", "name": episode.name, "detail": f"{len(expanded.input_ids)} tokens > {self.max_tokens}"}
        try:
            frames = np.stack([self.frame(episode.frame_paths[t], rng if self.augment else None) for t in plan.frames])
        except trajectories.BadEpisode as e:
            return {SKIPPED: e.reason, "name": episode.name, "detail": str(e)}
        return {
            "input_ids": expanded.input_ids,
            "labels": expanded.labels,
            "visual_index": expanded.visual_index,
            "frames": frames,
            "sample_id": np.asarray(element, dtype=np.int32),
        }


class SkipCounter:
    """grain filter dropping the samples a worker could not build; counts them and names each episode once."""

    def __init__(self, max_consecutive: int):
        self.counts: collections.Counter = collections.Counter()
        self._named: set[str] = set()
        self._consecutive = 0
        self._max_consecutive = max_consecutive  # a whole epoch skipped: the data can never fill a batch

    def __call__(self, sample: dict) -> bool:
        if SKIPPED not in sample:
            self._consecutive = 0
            return True
        self.counts[sample[SKIPPED]] += 1
        self._consecutive += 1
        if self._consecutive >= self._max_consecutive:
            raise UserError(f"every window of an epoch was skipped ({dict(self.counts)}); last: {sample['name']}: {sample['detail']}")
        if sample["name"] not in self._named:
            self._named.add(sample["name"])
            log.warning("skipping a window of %s: %s", sample["name"], sample["detail"])
        return False


@dataclass
class TrainPipeline:
    dataset: object  # grain IterDataset of batches
    num_windows: int  # window samples in the whole dataset (all shards)
    batches_per_epoch: int  # for this shard
    episodes_skipped: collections.Counter  # reason -> episodes, found while reading the folders
    windows_skipped: SkipCounter  # reason -> windows, found while building samples (this process)
    pad_id: int  # the tokenizer's pad id (what pad_batch fills input_ids with)


# What each batch key is padded with (windows.collate's values); input_ids take the tokenizer's pad id.
PAD_VALUES = {"labels": windows.IGNORE_INDEX, "attention_mask": False, "positions": 0, "visual_index": -1,
              "frames": 0, "frame_mask": False}


def pad_batch(batch: dict, shapes: dict[str, tuple[int, ...]], pad_id: int | None) -> dict:
    """`batch` with every array right-padded to `shapes[key]` (same batch size, no dim smaller), filled as
    windows.collate fills padding, so the result equals collating the same samples to the larger bucket."""
    out = {}
    for key, value in batch.items():
        target = tuple(shapes.get(key, value.shape))
        if target == value.shape:
            out[key] = value
            continue
        if len(target) != value.ndim or target[0] != value.shape[0] or any(t < d for t, d in zip(target, value.shape)):
            raise ValueError(f"batch key {key!r}: cannot pad shape {value.shape} to {target}")
        fill = pad_id if key == "input_ids" else PAD_VALUES.get(key)
        if fill is None:
            raise ValueError(f"batch key {key!r}: no padding value known (shape {value.shape} -> {target})")
        out[key] = np.pad(value, [(0, t - d) for t, d in zip(target, value.shape)], constant_values=fill)
    return out


def geometry_from_config(config) -> windows.WindowGeometry:
    return windows.WindowGeometry(
        num_frames=config.data.num_frames,
        actions_per_turn=config.agent.actions_per_turn,
        memory_frames=config.agent.memory_frames,
        tokens_per_frame=config.model.tokens_per_frame,
        max_frames=config.data.max_frames_per_sample,
        image_size=config.model.vision.image_size,
    )


def _resolve_shard(shard_index: int | None, shard_count: int | None) -> tuple[int, int]:
    if shard_index is None or shard_count is None:
        import jax

        shard_index, shard_count = jax.process_index(), jax.process_count()
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index={shard_index} must be in [0, shard_count={shard_count})")
    return shard_index, shard_count


def make_train_pipeline(
    config,
    tokenizer,
    folders: Sequence[str] | None = None,
    batch_size: int = 1,
    seed: int | None = None,
    shard_index: int | None = None,
    shard_count: int | None = None,
    verify_frames: bool = True,
) -> TrainPipeline:
    """The grain pipeline of this process's batches (batch_size is per process). Folders default to
    config.data.folders, seed to config.data.seed; the shard to this JAX process."""
    import grain

    folders = list(folders if folders is not None else config.data.folders)
    seed = config.data.seed if seed is None else seed
    shard_index, shard_count = _resolve_shard(shard_index, shard_count)
    geometry = geometry_from_config(config)
    data = trajectories.load_trajectories(folders, verify_frames=verify_frames)
    specs = windows.window_specs([e.actions for e in data.episodes], [len(e.instructions) for e in data.episodes], geometry.num_frames)
    too_short = sum(len(e.actions) < windows.MIN_RAW_ACTIONS for e in data.episodes)
    if too_short:  # docs/streamvln_facts.md, "Training windows": skipped as upstream does, counted but not an error
        data.skipped[f"fewer than {windows.MIN_RAW_ACTIONS} actions"] += too_short
    per_shard = len(specs) // shard_count
    if per_shard < batch_size:
        raise UserError(f"{folders}: {len(specs)} window samples over {shard_count} shard(s) cannot fill one batch of {batch_size}")
    builder = WindowBuilder(
        episodes=data.episodes,
        tokenizer=tokenizer,
        geometry=geometry,
        max_tokens=max(config.data.length_buckets),
        augment=config.data.augment,
        unmask_special_in_user=config.data.unmask_special_in_user,
    )
    # 2 epochs of consecutive skips contain one whole epoch: no window of this shard can be built.
    skips = SkipCounter(max_consecutive=2 * per_shard)
    pad = special_ids(tokenizer).pad
    ds = grain.MapDataset.source(WindowSource(specs)).shuffle(seed=seed).repeat()
    # random_map before the shard: a sample's rng is keyed by its global index, whatever the process count.
    ds = ds.random_map(builder, seed=seed)[shard_index::shard_count]
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(1, min(4, 2 * batch_size)), prefetch_buffer_size=2 * batch_size))
    if config.data.num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=config.data.num_workers))
    it = it.filter(skips).batch(
        batch_size,
        drop_remainder=True,
        batch_fn=functools.partial(
            windows.collate, buckets=config.data.length_buckets, max_frames=geometry.max_frames, image_size=geometry.image_size, pad_id=pad
        ),
    )
    return TrainPipeline(it, len(specs), per_shard // batch_size, data.skipped, skips, pad)


def make_train_iterator(config, tokenizer, folders=None, batch_size=1, seed=None, shard_index=None, shard_count=None):
    """A grain DatasetIterator of fixed-shape batches (dicts of numpy arrays, see windows.collate), endless
    over epochs. Checkpoint it with grain.checkpoint.CheckpointSave / CheckpointRestore (orbax) or
    get_state() / set_state(); a fresh iterator restored from a state yields the same next batches."""
    pipeline = make_train_pipeline(config, tokenizer, folders, batch_size, seed, shard_index, shard_count)
    return iter(pipeline.dataset)
