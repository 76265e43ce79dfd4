"""StreamVLN trajectory folders: reading (with bad-data checks) and writing. Layout: docs/data_format.md; the
release format: docs/streamvln_facts.md, "Trajectory data".

    <folder>/annotations.json                 [{"id", "video": "images/<name>", "instructions", "actions": [-1, a1, ...]}]
    <folder>/<video>/rgb/001.jpg ...          frame k+1 is the observation at step k
    <folder>/<video>/depth/001.png ...        optional, uint16 millimetres, one per rgb frame
    <folder>/<video>/poses.npy                optional, float32 [L,4,4] camera-to-world (habitat world frame)

Bad episodes (malformed record, missing/unreadable frame, len(actions) != frames, action outside 0..3) are
skipped, counted by reason and named once with logging.warning; an unreadable or empty folder is a UserError.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import re
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np
from PIL import Image

from streamvln_jax.errors import UserError
from streamvln_jax.text.dialogue import check_instruction
from streamvln_jax.vlnce.files import atomic_write

log = logging.getLogger(__name__)

ANNOTATIONS = "annotations.json"
DUMMY_ACTION = -1  # actions[0] of every record (docs/streamvln_facts.md, "Trajectory data")
NUM_ACTIONS = 4


class BadEpisode(Exception):
    """An episode that cannot be used; `reason` is the counter key, the message names the problem."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Episode:
    folder: str
    record_id: object
    video: str
    instructions: tuple[str, ...]
    actions: tuple[int, ...]  # raw, with the dummy -1 first; len == number of frames
    frame_paths: tuple[str, ...]
    depth_paths: tuple[str, ...] | None = None
    poses_path: str | None = None

    @property
    def name(self) -> str:
        return f"{os.path.join(self.folder, ANNOTATIONS)} id={self.record_id} video={self.video}"


@dataclass
class TrajectorySet:
    episodes: list[Episode]
    skipped: collections.Counter = field(default_factory=collections.Counter)  # reason -> episodes

    @property
    def num_skipped(self) -> int:
        return sum(self.skipped.values())


def _frame_sort_key(filename: str):
    stem = os.path.splitext(filename)[0]
    # Numeric order for numbered frames (001.jpg, ..., 1000.jpg); the official code sorts names, which agrees
    # for zero-padded names.
    return (0, int(stem), filename) if stem.isdigit() else (1, 0, filename)


def list_frames(directory: str, extension: str) -> list[str]:
    names = [n for n in os.listdir(directory) if n.lower().endswith(extension)]
    return [os.path.join(directory, n) for n in sorted(names, key=_frame_sort_key)]


def read_annotations(folder: str) -> list:
    """The annotation records of one dataset folder; an unreadable or empty folder is a UserError."""
    path = os.path.join(folder, ANNOTATIONS)
    if not os.path.isdir(folder):
        raise UserError(f"dataset folder not found: {folder}")
    try:
        with open(path, encoding="utf-8") as f:
            records = json.load(f)
    except FileNotFoundError:
        raise UserError(f"{path}: missing; a dataset folder holds annotations.json and images/") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable ({e})") from None
    if not isinstance(records, list):
        raise UserError(f"{path}: the top level must be a list of episode records, found {type(records).__name__}")
    if not records:
        raise UserError(f"{path}: holds no episodes")
    return records


def _instructions(record: dict) -> tuple[str, ...]:
    value = record.get("instructions")
    if isinstance(value, str):
        value = [value]  # docs/streamvln_facts.md, "Trajectory data": a string gets wrapped
    if not isinstance(value, list) or not value or not all(isinstance(s, str) and s.strip() for s in value):
        raise BadEpisode("malformed record", "'instructions' must be a non-empty string or list of strings")
    for s in value:
        try:
            check_instruction(s)
        except ValueError as e:
            raise BadEpisode("malformed record", str(e)) from None
    return tuple(value)


def _actions(record: dict) -> tuple[int, ...]:
    actions = record.get("actions")
    if not isinstance(actions, list) or not actions or not all(isinstance(a, int) and not isinstance(a, bool) for a in actions):
        raise BadEpisode("malformed record", "'actions' must be a non-empty list of integers")
    if actions[0] != DUMMY_ACTION:
        raise BadEpisode("bad action", f"actions[0] must be the dummy {DUMMY_ACTION}, found {actions[0]}")
    for t, a in enumerate(actions[1:], start=1):
        if not 0 <= a < NUM_ACTIONS:
            raise BadEpisode("bad action", f"actions[{t}] = {a} is outside 0..3")
    return tuple(actions)


def _check_readable(path: str) -> None:
    try:
        with Image.open(path) as im:
            im.size  # header parsed; a full decode happens when the frame is used
    except (OSError, ValueError) as e:
        raise BadEpisode("unreadable frame", f"frame {path} is unreadable ({e})") from None


def parse_episode(folder: str, record, verify_frames: bool = True) -> Episode:
    """Validate one record against its files; raises BadEpisode naming the problem."""
    if not isinstance(record, dict) or not isinstance(record.get("video"), str):
        raise BadEpisode("malformed record", "a record must be an object with a string 'video'")
    instructions, actions = _instructions(record), _actions(record)
    video_dir = os.path.join(folder, record["video"])
    rgb_dir = os.path.join(video_dir, "rgb")
    if not os.path.isdir(rgb_dir):
        raise BadEpisode("missing frames", f"frame folder {rgb_dir} not found")
    frames = list_frames(rgb_dir, ".jpg")
    if len(frames) != len(actions):
        raise BadEpisode("frame count mismatch", f"{len(actions)} actions but {len(frames)} frames in {rgb_dir}")
    if verify_frames:
        for path in frames:
            _check_readable(path)
    depth = None
    depth_dir = os.path.join(video_dir, "depth")
    if os.path.isdir(depth_dir):
        depth = tuple(list_frames(depth_dir, ".png"))
        if len(depth) != len(frames):
            raise BadEpisode("frame count mismatch", f"{len(depth)} depth frames for {len(frames)} rgb frames in {depth_dir}")
    poses = os.path.join(video_dir, "poses.npy")
    return Episode(
        folder=folder,
        record_id=record.get("id"),
        video=record["video"],
        instructions=instructions,
        actions=actions,
        frame_paths=tuple(frames),
        depth_paths=depth,
        poses_path=poses if os.path.isfile(poses) else None,
    )


def load_trajectories(folders: Iterable[str], verify_frames: bool = True, progress: bool = False) -> TrajectorySet:
    """All usable episodes of several folders, in folder then record order; bad ones skipped and counted."""
    folders = [os.fspath(f) for f in folders]
    if not folders:
        raise UserError("no dataset folders given (data.folders is empty)")
    result = TrajectorySet(episodes=[])
    for folder in folders:
        records = read_annotations(folder)
        if progress:
            from tqdm import tqdm

            records = tqdm(records, desc=f"checking {folder}", unit="episode")
        for index, record in enumerate(records):
            try:
                result.episodes.append(parse_episode(folder, record, verify_frames))
            except BadEpisode as e:
                rid = record.get("id", f"#{index}") if isinstance(record, dict) else f"#{index}"
                log.warning("skipping episode %s id=%s: %s", os.path.join(folder, ANNOTATIONS), rid, e)
                result.skipped[e.reason] += 1
    if not result.episodes:
        raise UserError(f"no usable episodes in {folders} (skipped: {dict(result.skipped)})")
    return result


def load_frame(path: str) -> Image.Image:
    """A fully decoded RGB frame; raises BadEpisode('unreadable frame') on a truncated or corrupt file."""
    try:
        with Image.open(path) as im:
            im.load()
            return im if im.mode == "RGB" else im.convert("RGB")  # an RGB JPEG as decoded, not copied
    except (OSError, ValueError) as e:
        raise BadEpisode("unreadable frame", f"frame {path} is unreadable ({e})") from None


def load_depth(episode: Episode) -> np.ndarray:
    """float32 [L,H,W] depth in metres from the uint16 millimetre PNGs."""
    if episode.depth_paths is None:
        raise UserError(f"{episode.name}: has no depth/ folder")
    return np.stack([np.asarray(Image.open(p), dtype=np.float32) / 1000.0 for p in episode.depth_paths])


def load_poses(episode: Episode) -> np.ndarray:
    """float32 [L,4,4] camera-to-world matrices."""
    if episode.poses_path is None:
        raise UserError(f"{episode.name}: has no poses.npy")
    poses = np.load(episode.poses_path).astype(np.float32)
    if poses.shape != (len(episode.actions), 4, 4):
        raise UserError(f"{episode.poses_path}: expected shape ({len(episode.actions)}, 4, 4), found {poses.shape}")
    return poses


# ---------------------------------------------------------------------------------------------- writing


JPEG_QUALITY = 95  # of the frames write_episode writes (what collection stores)


def video_name(scene: str, dataset: str, episode_id: int) -> str:
    """The release's video naming: images/{scene}_{dataset}_{episode_id:06d}."""
    return f"images/{scene}_{dataset}_{int(episode_id):06d}"


def write_episode(
    folder: str,
    record_id: int,
    video: str,
    rgb: Sequence[np.ndarray],
    actions: Sequence[int],
    instructions: Sequence[str],
    depth_m: Sequence[np.ndarray] | None = None,
    poses: np.ndarray | None = None,
    jpeg_quality: int = JPEG_QUALITY,
) -> dict:
    """Write one episode's frames (rgb uint8 [H,W,3]; depth float metres [H,W]; poses [L,4,4]) and return
    its annotation record. `actions` must start with the dummy -1 and have one entry per frame."""
    if len(actions) != len(rgb) or not actions or actions[0] != DUMMY_ACTION:
        raise ValueError(f"{video}: actions must start with -1 and have one entry per frame ({len(actions)} vs {len(rgb)})")
    if not re.fullmatch(r"[\w./-]+", video):
        raise ValueError(f"video name {video!r} must be a relative path of word characters")
    video_dir = os.path.join(folder, video)
    os.makedirs(os.path.join(video_dir, "rgb"), exist_ok=True)
    for k, frame in enumerate(rgb, start=1):
        Image.fromarray(np.asarray(frame, dtype=np.uint8)).save(os.path.join(video_dir, "rgb", f"{k:03d}.jpg"), quality=jpeg_quality)
    if depth_m is not None:
        os.makedirs(os.path.join(video_dir, "depth"), exist_ok=True)
        for k, d in enumerate(depth_m, start=1):
            mm = np.clip(np.round(np.asarray(d, dtype=np.float64) * 1000.0), 0, 65535).astype(np.uint16)
            Image.fromarray(mm).save(os.path.join(video_dir, "depth", f"{k:03d}.png"))
    if poses is not None:
        np.save(os.path.join(video_dir, "poses.npy"), np.asarray(poses, dtype=np.float32))
    return {"id": record_id, "video": video, "instructions": list(instructions), "actions": [int(a) for a in actions]}


def write_annotations(folder: str, records: Sequence[dict]) -> str:
    """Writes annotations.json with `atomic_write` (a reader, or a run after a crash, never sees a half-written
    file)."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, ANNOTATIONS)
    with atomic_write(path) as f:
        f.write(json.dumps(list(records), ensure_ascii=False))  # one C-encoded string: ~4x json.dump's speed
    return path
