"""Results files shared by `streamvln-jax eval` and the JAX-free Habitat worker (stdlib only, Python >= 3.9).

One JSON line per episode in `results.jsonl` (or `results.rank<R>.jsonl` with several workers), flushed and
fsynced per record so a kill loses nothing already written; a rerun skips the episodes already there.
A writer holds an exclusive lock (`<results file>.lock`, vlnce.files.FolderLock) for as long as it writes, so a
second writer of the same rank and `merge_results` both refuse to run beside it, naming its pid and host. The
folder's producer is in `provenance.json` (vlnce.provenance, `claim_results`); summaries name it. A record with
an `error` field is an episode that failed (its reason); it counts as done on a rerun unless failures are
retried, and the summary counts it apart.
"""

from __future__ import annotations

import json
import os
from typing import Dict, Iterable, List, Optional, Sequence, Set

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.files import FolderLock, append_line, strict_json, write_json_atomic, write_lines_atomic
from streamvln_jax.vlnce.metrics import summarize

RESULTS = "results.jsonl"
SUMMARY = "summary.json"


def shard_episodes(episodes: Sequence, rank: int, world_size: int) -> list:
    """docs/streamvln_facts.md, "Streaming inference": each rank
    takes episodes[rank::world_size] of every scene, scenes sorted."""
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


def _holds_results(folder: str) -> bool:
    return any(_is_results_file(n) or n.startswith("summary") for n in os.listdir(folder))


def claim_results(out_dir: str, producer: dict, overwrite: bool = False, defaults: Optional[dict] = None) -> dict:
    """Claims a results folder for `producer` (vlnce.provenance.claim): another producer's folder is refused,
    or moved aside with `overwrite`."""
    from streamvln_jax.vlnce.provenance import claim

    return claim(out_dir, producer, _holds_results, overwrite, defaults=defaults)


def is_failed(record: dict) -> bool:
    return bool(record.get("error"))


def done_keys(records: Iterable[dict], retry_failed: bool = False) -> Set[str]:
    """Keys of the episodes a rerun skips: every recorded one, or only the scored ones with `retry_failed`."""
    return {episode_key(r["scene_id"], r["episode_id"]) for r in records if not (retry_failed and is_failed(r))}


def _lock(path: str) -> FolderLock:
    return FolderLock(path + ".lock")


class ResultWriter:
    """Appends records as JSON lines, flushed and fsynced one by one, under the file's exclusive lock."""

    def __init__(self, path: str):
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        self._lock = _lock(path)
        if not self._lock.acquire():
            raise UserError(f"{path} is being written by {self._lock.holder()} (it holds {self._lock.path}): "
                            "two runs with the same --rank and --out?")
        _end_partial_line(path)
        self._file = open(path, "a", encoding="utf-8")
        self.path = path

    def write(self, record: dict) -> None:
        append_line(self._file, record)

    def close(self) -> None:
        if self._file.closed:
            return
        self._file.close()
        self._lock.release()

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


def merge_records(records: Iterable[dict]) -> Dict[str, dict]:
    """One record per episode: the first scored one, else the first failed one."""
    merged: Dict[str, dict] = {}
    for record in records:
        key = episode_key(record["scene_id"], record["episode_id"])
        if key not in merged or (is_failed(merged[key]) and not is_failed(record)):
            merged[key] = record
    return merged


def summary_of(records: Sequence[dict], folder: str, **extra) -> dict:
    """summarize(records) with the folder's producer (provenance.json) and `extra`, as strict JSON: undefined
    means (NaN) are null, counted in `undefined_values`."""
    from streamvln_jax.vlnce.provenance import read_provenance

    summary = summarize(list(records))
    provenance = read_provenance(folder)
    summary.update(extra, producer=provenance["producer"] if provenance else None)
    summary, undefined = strict_json(summary)
    summary["undefined_values"] = undefined
    return summary


def write_summary(folder: str, summary: dict, name: str = SUMMARY) -> None:
    write_json_atomic(os.path.join(folder, name), summary, indent=1)


def merge_results(out_dir: str) -> dict:
    """Deduplicates every rank's records into results.jsonl (merge_records), removes the rank files and writes
    summary.json; returns the summary. Refuses while any results file of `out_dir` is still being written."""
    if not os.path.isdir(out_dir):
        raise UserError(f"{out_dir}: no such results folder")
    names = sorted(filter(_is_results_file, os.listdir(out_dir)))
    locks = []
    try:
        for name in names:
            lock = _lock(os.path.join(out_dir, name))
            if not lock.acquire():
                raise UserError(f"{os.path.join(out_dir, name)} is still being written by {lock.holder()} (it "
                                f"holds {lock.path}); merge once every rank has finished")
            locks.append(lock)
        merged = merge_records(read_results(out_dir))
        write_lines_atomic(os.path.join(out_dir, RESULTS), merged.values(), allow_nan=True)  # as ResultWriter
        for name in names:
            if name != RESULTS:
                os.remove(os.path.join(out_dir, name))
        summary = summary_of(merged.values(), out_dir, rank_files=len(names))
        write_summary(out_dir, summary)
    finally:
        for lock in locks:
            lock.release()
    return summary
