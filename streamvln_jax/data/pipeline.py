"""The training input pipeline (grain): sources -> mixture order -> decode/tokenise -> shard -> batch.

    open_sources                              navigation windows and the co-training sources (data/sources.py)
    mixture order                             (source, spec) elements: proportional or task-grouped (data/mixture.py)
      .random_map(MixtureBuilder)             decode, augmentation, tokenisation; rng from (seed, global index)
      [shard_index::shard_count]              each JAX process takes every shard_count-th element (lazily)
      .to_iter_dataset().mp_prefetch(n)       n worker processes run everything above (0: in this process)
      .filter(skipped samples, counted)       runs in the main process, so the counts are complete
      .batch(collate)                         fixed shapes, see windows.collate

Batching: every batch is padded to the smallest length bucket that fits its longest sample, and to the smallest
frame-slot count of the sources that fits its most frames (no grouping by bucket). Grouping would need a
stateful, buffered stage that makes resume and worker elasticity harder, and StreamVLN windows span a narrow
range (window 0 has no memory, the others ~1.6k tokens more), so few shapes are compiled and the padding cost is
small; a task-grouped mixture puts one source's samples in each step, so its steps pad to that source's sizes.
Everything up to the batch is a pure function of the element index, so the iterator state (grain's
get_state/set_state, saved with orbax through grain.checkpoint.CheckpointSave) resumes exactly the batches an
uninterrupted run would have seen.

Several processes: the stream is endless (.repeat()), every process draws one batch per step and has the same
number of batches per epoch (len // shard_count // batch_size), so no process runs out early and there is no
partial last batch. The builder's rng depends on the *global* element index, so process i's k-th sample is
global element i + k * shard_count with the same tokens and augmentation whatever the process count: the global
batch of step s is the same set of samples on 1 or N processes (rows in another order). The one shape chosen per
process, the length bucket, is agreed across processes by train/batches.AgreedShapes before the step (each
process pads its batch to the largest bucket any process needs); `pad_batch` does that padding.
"""

from __future__ import annotations

import collections
import functools
import logging
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from streamvln_jax.data import image as image_ops
from streamvln_jax.data import mixture, selection, sources, trajectories, video, windows
from streamvln_jax.errors import UserError
from streamvln_jax.text import dialogue
from streamvln_jax.text.tokenizer import special_ids

log = logging.getLogger(__name__)

SKIPPED = sources.SKIPPED  # key of the marker a worker returns for a sample it could not build


@dataclass
class WindowBuilder:
    """Builds one sample (numpy arrays of variable length) from a window spec; picklable for worker processes."""

    episodes: Sequence[trajectories.Episode]
    tokenizer: object
    geometry: windows.WindowGeometry
    max_tokens: int
    augment: bool = False
    frame_decoder: str = "pil"  # config.FRAME_DECODERS
    unmask_special_in_user: bool = True
    # The ids of the messages every window shares (dialogue.encode_window_dialogue's memo), filled as windows are
    # built; each worker process fills its own copy.
    message_ids: dict = field(default_factory=dict, repr=False)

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
            memo=self.message_ids,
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
        """A JPEG as a uint8 model-size frame: pil = PIL decode + bicubic resize (the agent's preprocess_rgb),
        ffmpeg = FFmpeg's decode scaled from YUV in one pass. Augmentation (an rng) works on the full-size frame,
        as the official pipeline's (docs/streamvln_facts.md, "Augmentation"): the chosen decoder decodes it at
        full size, and the augmented frame is resized with PIL."""
        size = self.geometry.image_size
        if self.frame_decoder == "ffmpeg" and rng is None:
            return video.decode_image(path, size, what="frame")
        img = trajectories.load_frame(path) if self.frame_decoder == "pil" else video.decode_image(path, what="frame")
        if rng is not None:
            img = image_ops.augment_frame(img, rng)
        return image_ops.preprocess_rgb(img, size)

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
        roles = [windows.ROLE_MEMORY] * len(plan.memory_frames) + [windows.ROLE_CURRENT] * len(plan.turn_frames)
        return {
            "input_ids": expanded.input_ids,
            "labels": expanded.labels,
            "visual_index": expanded.visual_index,
            "frames": frames,
            "frame_roles": np.asarray(roles, np.int8),
            "sample_id": np.asarray(element, dtype=np.int32),
        }


@dataclass
class NavigationSource:
    """The navigation windows of trajectory folders (oracle or DAgger) as a mixture `sources.Source`."""

    name: str
    specs: np.ndarray
    max_frames: int
    read_skipped: collections.Counter
    build: WindowBuilder

    def __call__(self, spec: np.ndarray, rng: np.random.Generator) -> dict:
        return self.build(spec, rng)

    def trajectory_lengths(self) -> np.ndarray:
        """The steps of each window's episode: for the oracle's trajectories, a measure of the goal's distance."""
        return np.array([len(self.build.episodes[e].actions) for e in self.specs[:, 0]], np.int64)


class SkipCounter:
    """grain filter dropping the samples a worker could not build; counts them by reason and by source and names
    each item once."""

    def __init__(self, max_consecutive: int, source_names: Sequence[str] = ("navigation",)):
        self.counts: collections.Counter = collections.Counter()  # reason -> samples
        self.by_source: collections.Counter = collections.Counter()  # source name -> samples
        self._names = tuple(source_names)
        self._named: set[str] = set()
        self._consecutive = 0
        self._max_consecutive = max_consecutive  # a whole epoch skipped: the data can never fill a batch

    def __call__(self, sample: dict) -> bool:
        source = self._names[sample["source"]]
        for marker in sample.pop(mixture.REPLACED):
            self._count(source, marker)
        if SKIPPED not in sample:
            self._consecutive = 0
            return True
        self._count(source, sample)
        self._consecutive += 1
        if self._consecutive >= self._max_consecutive:
            raise UserError(f"every sample of an epoch was skipped ({dict(self.counts)}); last: {sample['name']}: "
                            f"{sample['detail']}")
        return False

    def _count(self, source: str, marker: dict) -> None:
        self.counts[marker[SKIPPED]] += 1
        self.by_source[source] += 1
        if marker["name"] not in self._named:
            self._named.add(marker["name"])
            log.warning("skipping a sample of source %s, %s: %s", source, marker["name"], marker["detail"])


@dataclass
class TrainPipeline:
    dataset: object  # grain IterDataset of batches
    num_windows: int  # samples in one epoch of the mixture (all shards)
    batches_per_epoch: int  # for this shard
    episodes_skipped: collections.Counter  # reason -> items (episodes, records, documents) dropped while reading
    windows_skipped: SkipCounter  # reason / source -> samples, found while building samples (this process)
    pad_id: int  # the tokenizer's pad id (what pad_batch fills input_ids with)
    source_names: tuple[str, ...]  # batch["source"] indexes this
    source_sizes: tuple[int, ...]  # items (nav: windows) per source
    read_skipped: dict  # source name -> Counter of what its reader dropped


# What each batch key is padded with (windows.collate's values); input_ids take the tokenizer's pad id.
PAD_VALUES = {"labels": windows.IGNORE_INDEX, "attention_mask": False, "positions": 0, "visual_index": -1,
              "frames": 0, "frame_mask": False, "frame_roles": -1}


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


def navigation_source(config, tokenizer, name: str, folders: Sequence[str], annotations=(), seed: int = 0,
                      verify_frames: bool = True) -> NavigationSource:
    """The windows of trajectory folders; `annotations` (config.AnnotationConfig, one per folder) select episodes."""
    geometry = geometry_from_config(config)
    episodes, skipped = [], collections.Counter()
    for k, folder in enumerate(folders):
        data = trajectories.load_trajectories([folder], verify_frames=verify_frames)
        skipped.update(data.skipped)
        chosen = data.episodes
        if annotations:
            a = annotations[k]
            chosen = selection.select(chosen, a.selection, seed, f"{name}:{folder}", a.subset, key=lambda e: e.video)
        episodes += chosen
    specs = windows.window_specs([e.actions for e in episodes], [len(e.instructions) for e in episodes],
                                 geometry.num_frames)
    too_short = sum(len(e.actions) < windows.MIN_RAW_ACTIONS for e in episodes)
    if too_short:  # docs/streamvln_facts.md, "Training windows": skipped as upstream does, counted but not an error
        skipped[f"fewer than {windows.MIN_RAW_ACTIONS} actions"] += too_short
    if not specs:
        raise UserError(f"mixture source {name!r} (trajectories): no windows in {list(folders)} "
                        f"(skipped: {dict(skipped)})")
    builder = WindowBuilder(
        episodes=episodes,
        tokenizer=tokenizer,
        geometry=geometry,
        max_tokens=max(token_buckets(config)),
        augment=config.data.augment,
        frame_decoder=config.data.frame_decoder,
        unmask_special_in_user=config.data.unmask_special_in_user,
    )
    return NavigationSource(name, np.asarray(specs, np.int64).reshape(-1, 3), geometry.max_frames, skipped, builder)


def _records(annotation, name: str, seed: int) -> list:
    records = sources.read_json_records(annotation.path)
    return selection.select(records, annotation.selection, seed, f"{name}:{annotation.path}", annotation.subset,
                            key=lambda r: str(r.get("video", "")) if isinstance(r, dict) else "")


def _documents(annotation, name: str, seed: int) -> list[tuple[str, object]]:
    """MMC4: the selection picks files of a folder (the official end:N), or documents of one file."""
    where = f"{name}:{annotation.path}"
    if os.path.isdir(annotation.path):
        files = selection.select(selection.list_documents(annotation.path), annotation.selection, seed, where)
        return [(f, doc) for f in files for doc in sources.read_json_records(f)]
    return [(annotation.path, doc) for doc in _records(annotation, name, seed)]


def conversation_source(config, tokenizer, source_config, seed: int) -> sources.ConversationSource:
    name, kind, media = source_config.name, source_config.kind, source_config.media
    skipped: collections.Counter = collections.Counter()
    items: list = []
    for a in source_config.annotations:
        if kind == "llava_video":
            items += sources.video_qa_items(_records(a, name, seed), a.path, media, source_config.num_frames, skipped)
        elif kind == "scanqa":
            items += sources.scene_qa_items(_records(a, name, seed), a.path, media, source_config.num_frames, skipped)
        else:
            items += sources.document_items(_documents(a, name, seed), media, skipped)
    sources.finish_reading(name, kind, len(items), skipped)
    frames = sources.MMC4_MAX_IMAGES if kind == "mmc4" else source_config.num_frames
    return sources.ConversationSource(name, items, tokenizer, config.model.vision.image_size,
                                      config.model.tokens_per_frame, max(token_buckets(config)), frames,
                                      config.data.unmask_special_in_user, skipped)


def open_sources(config, tokenizer, folders: Sequence[str], seed: int, verify_frames: bool = True) -> list:
    """The mixture's sources (config.mixture.sources), or the navigation windows of `folders` alone."""
    if not config.mixture.sources:
        return [navigation_source(config, tokenizer, "navigation", folders, seed=seed, verify_frames=verify_frames)]
    if folders:
        raise UserError("data.folders (or --data) and mixture.sources are both set: list the trajectory folders "
                        "as the annotations of a mixture source of kind trajectories")
    names = [s.name for s in config.mixture.sources]
    if not all(names) or len(set(names)) != len(names):
        raise UserError(f"mixture.sources: every source needs a unique name, found {names}")
    out = []
    for s in config.mixture.sources:
        if not s.annotations:
            raise UserError(f"mixture source {s.name!r}: no annotations (paths) given")
        if s.kind == "trajectories":
            out.append(navigation_source(config, tokenizer, s.name, [a.path for a in s.annotations], s.annotations,
                                         seed, verify_frames))
        else:
            out.append(conversation_source(config, tokenizer, s, seed))
    return out


def token_buckets(config) -> tuple[int, ...]:
    """data.length_buckets with every source's own buckets."""
    return tuple(sorted(set(config.data.length_buckets).union(*(s.length_buckets for s in config.mixture.sources))))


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
    """The grain pipeline of this process's batches (batch_size is per process). The sources are
    config.mixture.sources, or the navigation windows of `folders` (default config.data.folders); the seed
    defaults to config.data.seed, the shard to this JAX process."""
    import grain

    folders = list(folders if folders is not None else config.data.folders)
    seed = config.data.seed if seed is None else seed
    shard_index, shard_count = _resolve_shard(shard_index, shard_count)
    geometry = geometry_from_config(config)
    if config.data.curriculum_steps and config.mixture.sources:
        raise UserError("data.curriculum_steps: the curriculum orders the navigation windows of data.folders alone; "
                        "it does not combine with mixture.sources")
    mixed = open_sources(config, tokenizer, folders, seed, verify_frames)
    names = tuple(s.name for s in mixed)
    if config.data.curriculum_steps:
        order = mixture.CurriculumOrder(mixture.elements(0, mixed[0].specs), mixed[0].trajectory_lengths(),
                                        config.data.curriculum_steps * batch_size * shard_count,
                                        config.data.curriculum_start, seed)
        ds, total = grain.MapDataset.source(order), len(mixed[0].specs)
    elif config.mixture.order == "task_grouped":
        order = mixture.TaskGroupedOrder(mixed, batch_size * shard_count, seed)
        ds, total = grain.MapDataset.source(order), order.epoch_length
    else:
        ds = mixture.proportional(mixed, [s.weight for s in config.mixture.sources] or [0.0], seed)
        total = sum(len(s.specs) for s in mixed)
    per_shard = total // shard_count
    if per_shard < batch_size:
        raise UserError(f"{list(names)}: {total} samples over {shard_count} shard(s) cannot fill one batch of "
                        f"{batch_size}")
    # 2 epochs of consecutive skips contain one whole epoch: no sample of this shard can be built.
    skips = SkipCounter(max_consecutive=2 * per_shard, source_names=names)
    pad = special_ids(tokenizer).pad
    # random_map before the shard: a sample's rng is keyed by its global index, whatever the process count.
    # In a mixture a bad item is replaced by another of its source: a task-grouped step never mixes sources, and a
    # global batch is the same set of samples on 1 or N processes even with bad data. (The navigation-only
    # pipeline drops them.)
    substitutes = 8 if config.mixture.sources else 0
    ds = ds.random_map(mixture.MixtureBuilder(mixed, substitutes), seed=seed)[shard_index::shard_count]
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(1, min(4, 2 * batch_size)), prefetch_buffer_size=2 * batch_size))
    if config.data.num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=config.data.num_workers))
    frame_slots = tuple(sorted({s.max_frames for s in mixed}))
    it = it.filter(skips).batch(
        batch_size,
        drop_remainder=True,
        batch_fn=functools.partial(
            windows.collate, buckets=token_buckets(config), max_frames=frame_slots, image_size=geometry.image_size,
            pad_id=pad,
        ),
    )
    read_skipped = {s.name: s.read_skipped for s in mixed}
    return TrainPipeline(it, total, per_shard // batch_size, sum(read_skipped.values(), collections.Counter()), skips,
                         pad, names, tuple(len(s.specs) for s in mixed), read_skipped)


def make_train_iterator(config, tokenizer, folders=None, batch_size=1, seed=None, shard_index=None, shard_count=None):
    """A grain DatasetIterator of fixed-shape batches (dicts of numpy arrays, see windows.collate), endless
    over epochs. Checkpoint it with grain.checkpoint.CheckpointSave / CheckpointRestore (orbax) or
    get_state() / set_state(); a fresh iterator restored from a state yields the same next batches."""
    pipeline = make_train_pipeline(config, tokenizer, folders, batch_size, seed, shard_index, shard_count)
    return iter(pipeline.dataset)
