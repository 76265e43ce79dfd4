"""Results files shared by `streamvln-jax eval` and the JAX-free Habitat worker (stdlib only, Python >= 3.9).

One JSON line per episode in `results.jsonl` (or `results.rank<R>.jsonl` with several workers), flushed and
fsynced per record so a kill loses nothing already written; a rerun skips the episodes already there.
"""

from __future__ import annotations

import json
import os
from typing import Dict, List, Sequence

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.metrics import summarize

RESULTS = "results.jsonl"
SUMMARY = "summary.json"


def shard_episodes(episodes: Sequence, rank: int, world_size: int) -> list:
    """REFERENCE Part I §5.1: each rank takes episodes[rank::world_size] of every scene, scenes sorted."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise UserError(f"--rank {rank} must be in [0, --world-size {world_size})")
    by_scene: Dict[str, list] = {}
    for episode in episodes:
        by_scene.setdefault(episode.scene_id, []).append(episode)
    return [e for scene in sorted(by_scene) for e in by_scene[scene][rank::world_size]]


def episode_key(scene_id: str, episode_id: str) -> str:
    return f"{scene_id}#{episode_id}"


def results_path(out_dir: str, rank: int, world_size: int) -> str:
    return os.path.join(out_dir, RESULTS if world_size == 1 else f"results.rank{rank}.jsonl")


def _is_results_file(name: str) -> bool:
    return name == RESULTS or (name.startswith("results.rank") and name.endswith(".jsonl"))


def read_results(out_dir: str) -> List[dict]:
    """Every complete record of results.jsonl and results.rank*.jsonl (a line cut by a kill is skipped)."""
    records: List[dict] = []
    if not os.path.isdir(out_dir):
        return records
    for name in sorted(filter(_is_results_file, os.listdir(out_dir))):
        with open(os.path.join(out_dir, name), encoding="utf-8") as handle:
            for line in handle:
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
    return records


class ResultWriter:
    """Appends records as JSON lines, flushed and fsynced one by one."""

    def __init__(self, path: str):
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        _end_partial_line(path)
        self._file = open(path, "a", encoding="utf-8")

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "ResultWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _end_partial_line(path: str) -> None:
    """A kill mid-line leaves a partial last line; end it so the next record starts on its own line."""
    if os.path.isfile(path) and os.path.getsize(path):
        with open(path, "rb") as handle:
            handle.seek(-1, os.SEEK_END)
            last = handle.read(1)
        if last != b"\n":
            with open(path, "ab") as handle:
                handle.write(b"\n")


def merge_results(out_dir: str) -> dict:
    """Deduplicates every rank's records into results.jsonl (first record of an episode wins), removes the rank
    files and writes summary.json; returns the summary."""

    merged: Dict[str, dict] = {}
    for record in read_results(out_dir):
        merged.setdefault(episode_key(record["scene_id"], record["episode_id"]), record)
    tmp = os.path.join(out_dir, RESULTS + ".tmp")
    with open(tmp, "w", encoding="utf-8") as handle:
        for record in merged.values():
            handle.write(json.dumps(record) + "\n")
    os.replace(tmp, os.path.join(out_dir, RESULTS))
    for name in os.listdir(out_dir):
        if name != RESULTS and _is_results_file(name):
            os.remove(os.path.join(out_dir, name))
    summary = summarize(list(merged.values()))
    with open(os.path.join(out_dir, SUMMARY), "w", encoding="utf-8") as handle:
        json.dump(summary, handle, indent=1)
    return summary
