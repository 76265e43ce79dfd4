"""The sources of a co-training mixture (docs/streamvln_facts.md, "Co-training data"), each read from the files its
release ships and built into one sample contract:

    input_ids, labels, visual_index     int32 [n] (windows.expand_placeholders: every <image> is a frame's slots)
    frames                              uint8 [F, S, S, 3], the frames in placeholder order
    frame_roles                         int8 [F], windows.ROLE_* (current view, memory, video frame, document image)
    sample_id                           int32 [3], the source's own ids (for nav windows: episode, instruction, start)

A source is a `Source`: its items as int64 [n, 3] specs, a builder `(spec, rng) -> sample or skip marker`, the
most frames one of its samples has, and what its reader skipped. Readers drop what they can check without
decoding (malformed records, missing files, placeholder counts, documents without images) and count it by
reason; builders return a skip marker (pipeline.SKIPPED) for what only decoding shows (a corrupt video, an
unreadable image, a sample longer than the largest bucket). A source left with no items is a UserError.

    kind           annotation paths                               media root holds
    trajectories   trajectory folders (annotations.json)          (the folders themselves)
    llava_video    *_qa_processed.json lists                      <data_source>/<video>.mp4
    scanqa         ScanQA / SQA3D json lists (LLaVA-3D style)     <video>/*.jpg  (video = "scannet/<scene>")
    mmc4           a folder of .jsonl / .json documents, or one   <image_name>
"""

from __future__ import annotations

import collections
import json
import logging
import os
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np
from PIL import Image

from streamvln_jax.data import image as image_ops
from streamvln_jax.data import trajectories, video, windows
from streamvln_jax.data.trajectories import BadEpisode
from streamvln_jax.errors import UserError
from streamvln_jax.text import dialogue
from streamvln_jax.text.strings import SYSTEM_MESSAGE
from streamvln_jax.text.tokenizer import IMAGE_TOKEN, MEMORY_TOKEN, special_ids

log = logging.getLogger(__name__)

SKIPPED = "skipped"  # key of the marker a builder returns for a sample it could not build
IMAGE = IMAGE_TOKEN
VIDEO = "<video>"
SCANQA_KEEP_EVERY = 10  # docs/streamvln_facts.md, "Co-training data": every 10th jpg of a scene, then a fixed stride
MMC4_MAX_IMAGES = 6
# Literal placeholder strings in web text are escaped so that they stay text (as upstream does for <image>).
_ESCAPES = {IMAGE_TOKEN: "<IMAGE>", MEMORY_TOKEN: "<MEMORY>"}


class Source(Protocol):
    name: str
    specs: np.ndarray  # int64 [n, 3]
    max_frames: int
    read_skipped: collections.Counter  # reason -> items dropped by the reader

    def __call__(self, spec: np.ndarray, rng: np.random.Generator) -> dict: ...


def skip(reason: str, name: str, detail: str) -> dict:
    return {SKIPPED: reason, "name": name, "detail": detail}


def escape(text: str) -> str:
    for raw, escaped in _ESCAPES.items():
        text = text.replace(raw, escaped)
    return text


# ----------------------------------------------------------------------------------------------- conversations


def read_turns(record: dict) -> tuple[tuple[str, str], ...]:
    """(role, text) pairs of a LLaVA-style `conversations` list: human -> user, gpt -> assistant, alternating from
    the user, ending with the assistant."""
    turns = record.get("conversations")
    if not isinstance(turns, list) or len(turns) < 2 or len(turns) % 2:
        raise BadEpisode("malformed record", "'conversations' must be a list of human/gpt turn pairs")
    out = []
    for k, turn in enumerate(turns):
        expected = "human" if k % 2 == 0 else "gpt"
        if not isinstance(turn, dict) or turn.get("from") != expected or not isinstance(turn.get("value"), str):
            raise BadEpisode("malformed record", f"conversations[{k}] must be {{'from': '{expected}', 'value': str}}")
        out.append(("user" if expected == "human" else "assistant", turn["value"]))
    return tuple(out)


def encode_conversation(tokenizer, turns: Sequence[tuple[str, str]], unmask_special_in_user: bool):
    """System message + turns, every message encoded on its own, assistant turns supervised
    (docs/streamvln_facts.md, "Dialogue template and labels")."""
    input_ids: list[int] = []
    supervised: list[bool] = []
    for role, content in (("system", SYSTEM_MESSAGE), *turns):
        piece = dialogue.encode_message(tokenizer, role, content)
        input_ids += piece
        supervised += [role == "assistant"] * len(piece)
    return input_ids, dialogue.mask_labels(tokenizer, input_ids, supervised, unmask_special_in_user)


def count_markers(turns, markers=(IMAGE, VIDEO)) -> list[int]:
    return [sum(text.count(m) for m in markers) for _, text in turns]


# ----------------------------------------------------------------------------------------------- items


class Item(Protocol):
    name: str

    def load(self, size: int) -> tuple[np.ndarray, int, tuple[tuple[str, str], ...]]:
        """(frames uint8 [F,S,S,3], their role, the turns with exactly F <image> placeholders)."""


@dataclass(frozen=True)
class VideoQAItem:
    """LLaVA-Video-178K: 32 uniform frames and the time instruction (docs/streamvln_facts.md, "Co-training data")."""

    name: str
    path: str
    turns: tuple[tuple[str, str], ...]
    num_frames: int

    def load(self, size):
        clip = video.decode_uniform(self.path, self.num_frames, size)
        times = ",".join(f"{t:.2f}s" for t in clip.times)
        instruction = (f"The video lasts for {clip.duration:.2f} seconds, and {self.num_frames} frames are uniformly "
                       f"sampled from it. These frames are located at {times}.Please answer the following questions "
                       "related to this video.\n")
        question = self.turns[0][1].replace(IMAGE + "\n", "").replace(IMAGE, "").replace(VIDEO, "")
        first = ("user", IMAGE * self.num_frames + "\n" + instruction + question)
        return clip.frames, windows.ROLE_VIDEO, (first, *self.turns[1:])


@dataclass(frozen=True)
class SceneQAItem:
    """ScanQA / SQA3D on ScanNet frames: the scene's <video> (or a lone <image>) is the selected jpgs."""

    name: str
    frame_paths: tuple[str, ...]
    turns: tuple[tuple[str, str], ...]

    def load(self, size):
        frames = np.stack([video.decode_image(p, size) for p in self.frame_paths])  # like the video QA frames
        marker = IMAGE * len(self.frame_paths)
        turns = tuple((role, text.replace(VIDEO, IMAGE).replace(IMAGE, marker) if role == "user" else text)
                      for role, text in self.turns)
        return frames, windows.ROLE_VIDEO, turns


@dataclass(frozen=True)
class DocumentItem:
    """An MMC4 document: its images interleaved with the text that follows each."""

    name: str
    image_paths: tuple[str, ...]
    turns: tuple[tuple[str, str], ...]

    def load(self, size):
        return np.stack([load_image(p, size) for p in self.image_paths]), windows.ROLE_IMAGE, self.turns


def load_image(path: str, size: int) -> np.ndarray:
    """uint8 [size,size,3]: a JPEG is decoded at the smallest DCT scale still at least `size` on both sides
    (PIL draft), then squashed to size x size with PIL bicubic (image.preprocess_rgb)."""
    try:
        with Image.open(path) as im:
            im.draft("RGB", (size, size))
            return image_ops.preprocess_rgb(im.convert("RGB"), size)
    except (OSError, ValueError) as e:
        raise BadEpisode("unreadable image", f"image {path} is unreadable ({e})") from None


@dataclass
class ConversationSource:
    """A `Source` of conversation items (video QA, scene QA, documents)."""

    name: str
    items: Sequence[Item]
    tokenizer: object
    image_size: int
    tokens_per_frame: int
    max_tokens: int
    max_frames: int
    unmask_special_in_user: bool = True
    read_skipped: collections.Counter = field(default_factory=collections.Counter)

    @property
    def specs(self) -> np.ndarray:
        specs = np.zeros((len(self.items), 3), np.int64)
        specs[:, 0] = np.arange(len(self.items))
        return specs

    def __call__(self, spec: np.ndarray, rng: np.random.Generator) -> dict:
        item = self.items[int(spec[0])]
        try:
            frames, role, turns = item.load(self.image_size)
        except BadEpisode as e:
            return skip(e.reason, item.name, str(e))
        ids, labels = encode_conversation(self.tokenizer, turns, self.unmask_special_in_user)
        try:
            expanded = windows.expand_placeholders(ids, labels, 0, len(frames), self.tokens_per_frame,
                                                   special_ids(self.tokenizer).pad)
        except ValueError as e:
            return skip("placeholder count", item.name, str(e))
        if len(expanded.input_ids) > self.max_tokens:
            return skip("too long", item.name, f"{len(expanded.input_ids)} tokens > {self.max_tokens}")
        return {"input_ids": expanded.input_ids, "labels": expanded.labels, "visual_index": expanded.visual_index,
                "frames": frames, "frame_roles": np.full(len(frames), role, np.int8),
                "sample_id": np.asarray(spec, np.int32)}


# ----------------------------------------------------------------------------------------------- readers


def read_json_records(path: str) -> list:
    """The records of a .json list (or one object) or a .jsonl file; a UserError naming the file otherwise."""
    try:
        with open(path, encoding="utf-8") as f:
            if path.endswith(".jsonl"):
                return [json.loads(line) for line in f if line.strip()]
            data = json.load(f)
    except FileNotFoundError:
        raise UserError(f"{path}: annotation file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable ({e})") from None
    if isinstance(data, dict):
        return [data]
    if not isinstance(data, list):
        raise UserError(f"{path}: the top level must be a list of records, found {type(data).__name__}")
    return data


def _parse_all(records, where: str, parse: Callable, skipped: collections.Counter) -> list:
    """parse(record) for every record; a BadEpisode is counted and its first occurrence per reason logged."""
    items = []
    for index, record in enumerate(records):
        try:
            items.append(parse(record))
        except BadEpisode as e:
            rid = record.get("id", f"#{index}") if isinstance(record, dict) else f"#{index}"
            if not skipped[e.reason]:
                log.warning("%s: skipping record id=%s (%s); further records skipped for this reason are counted",
                            where, rid, e)
            skipped[e.reason] += 1
    return items


def video_qa_items(records: list, path: str, media: str, num_frames: int, skipped) -> list[VideoQAItem]:
    def parse(record):
        if not isinstance(record, dict) or not all(isinstance(record.get(k), str) for k in ("video", "data_source")):
            raise BadEpisode("malformed record", "a record needs string 'video' and 'data_source'")
        turns = read_turns(record)
        counts = count_markers(turns)
        if counts[0] != 1 or sum(counts) != 1:
            raise BadEpisode("placeholder count", f"expected one <image> in the first human turn, found {counts}")
        file = os.path.join(media, record["data_source"], record["video"])
        if not os.path.isfile(file):
            raise BadEpisode("missing video", f"video {file} not found")
        return VideoQAItem(f"{path} id={record.get('id')} video={file}", file, turns, num_frames)

    return _parse_all(records, path, parse, skipped)


def scene_frames(folder: str, count: int) -> tuple[str, ...]:
    """Every 10th jpg of a scene folder (numeric order), then `count` at a fixed stride, repeated when fewer
    (docs/streamvln_facts.md, "Co-training data")."""
    kept = trajectories.list_frames(folder, ".jpg")[::SCANQA_KEEP_EVERY]
    if not kept:
        raise BadEpisode("missing frames", f"no jpg frames in {folder}")
    stride = max(1, len(kept) // count)
    index = np.arange(count) * stride if len(kept) >= count else np.arange(count) * len(kept) // count
    return tuple(kept[i] for i in index)


def scene_qa_items(records: list, path: str, media: str, num_frames: int, skipped) -> list[SceneQAItem]:
    listings: dict[str, tuple[str, ...]] = {}

    def parse(record):
        if not isinstance(record, dict) or not isinstance(record.get("video"), str):
            raise BadEpisode("malformed record", "a record needs a string 'video' (scannet/<scene>)")
        turns = read_turns(record)
        counts = count_markers(turns)
        if counts[0] != 1 or sum(counts) != 1:
            raise BadEpisode("placeholder count", f"expected one <video> (or <image>) in the first human turn, "
                                                  f"found {counts}")
        folder = os.path.join(media, record["video"])
        if folder not in listings:
            listings[folder] = scene_frames(folder, num_frames) if os.path.isdir(folder) else ()
        if not listings[folder]:
            raise BadEpisode("missing frames", f"scene folder {folder} not found or without jpgs")
        return SceneQAItem(f"{path} id={record.get('id')} video={record['video']}", listings[folder], turns)

    return _parse_all(records, path, parse, skipped)


def document_turns(sentences: Sequence[str], indices: Sequence[int]) -> tuple[tuple[str, str], ...]:
    """Image i opens a user turn ("<image>.", the first one after the text before it) answered by the text from its
    matched sentence to the next image's (docs/streamvln_facts.md, "Co-training data")."""
    sentences = [escape(s) for s in sentences]
    turns = []
    for k, start in enumerate(indices):
        end = indices[k + 1] if k + 1 < len(indices) else len(sentences)
        prefix = "".join(sentences[:start]) if k == 0 else ""
        turns += [("user", prefix + IMAGE + "."), ("assistant", "".join(sentences[start:end]))]
    return tuple(turns)


def _document_images(doc: dict, media: str) -> list[tuple[int, str]]:
    """(matched sentence, image path) of the first MMC4_MAX_IMAGES images, ordered by sentence (stable)."""
    infos = doc.get("image_info")
    if not isinstance(infos, list):
        raise BadEpisode("malformed record", "a document needs 'image_info', a list")
    if not infos:
        raise BadEpisode("no images", "a document without images")
    kept = []
    for info in infos[:MMC4_MAX_IMAGES]:
        info = info if isinstance(info, dict) else {}
        index, name = info.get("matched_text_index"), info.get("image_name")
        if not isinstance(name, str) or not isinstance(index, int) or not 0 <= index < len(doc["text_list"]):
            raise BadEpisode("malformed record", "image_info entries need 'image_name' and a 'matched_text_index' "
                                                 "inside text_list")
        kept.append((index, os.path.join(media, name)))
    return sorted(kept, key=lambda pair: pair[0])


def document_items(documents: Sequence[tuple[str, object]], media: str, skipped) -> list[DocumentItem]:
    """Items of (file, document) pairs."""
    def parse(pair):
        file, doc = pair
        if not isinstance(doc, dict) or not isinstance(doc.get("text_list"), list) or \
                not all(isinstance(s, str) for s in doc["text_list"]):
            raise BadEpisode("malformed record", "a document needs 'text_list', a list of strings")
        kept = _document_images(doc, media)
        return DocumentItem(f"{file} url={doc.get('url')}", tuple(p for _, p in kept),
                            document_turns(doc["text_list"], [i for i, _ in kept]))

    return _parse_all(documents, media, parse, skipped)


def finish_reading(name: str, kind: str, count: int, skipped: collections.Counter) -> None:
    if skipped:
        log.warning("source %s (%s): skipped while reading: %s", name, kind, dict(skipped))
    if not count:
        raise UserError(f"mixture source {name!r} ({kind}): no usable items (skipped: {dict(skipped)})")
