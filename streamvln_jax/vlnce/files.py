"""Durable writes (`atomic_write` and its JSON forms) and writer locks, shared by every writer of a file or folder
(stdlib only, Python >= 3.9).

A lock is a file held with an exclusive POSIX `flock` (released by the kernel when its process dies, so a killed
writer never leaves a stale lock) that names its holder as `pid@host`; a second writer is refused with that name.
"""

from __future__ import annotations

import contextlib
import fcntl
import gzip
import io
import json
import math
import os
import socket
from typing import Any, Iterator, Tuple

from streamvln_jax.errors import UserError


def fsync_dir(folder: str) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(folder: str) -> None:
    """Flushes every file and folder under `folder` to disk (before a log line or a rename announces them)."""
    for root, _, files in os.walk(folder):
        for name in files:
            with open(os.path.join(root, name), "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(root)


def strict_json(value: Any) -> Tuple[Any, int]:
    """(value with every NaN / infinity replaced by None, how many were replaced): JSON has no NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        return None, 1
    if isinstance(value, dict):
        pairs = [(k, strict_json(v)) for k, v in value.items()]
        return {k: v for k, (v, _) in pairs}, sum(n for _, (_, n) in pairs)
    if isinstance(value, (list, tuple)):
        items = [strict_json(v) for v in value]
        return [v for v, _ in items], sum(n for _, n in items)
    return value, 0


@contextlib.contextmanager
def atomic_write(path: str, binary: bool = False, compress: bool = False) -> Iterator[Any]:
    """A handle (UTF-8 text, or bytes with `binary`; gzip-compressed with `compress`) on a temporary file beside
    `path` that, once the block ends, is fsynced and replaces `path`, and the folder is fsynced after: a crash
    leaves either the old file or the new one, never a part. An error in the block leaves `path` as it was."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as raw:
            zipped = gzip.GzipFile(os.path.basename(path), "wb", fileobj=raw) if compress else None
            stream = zipped or raw
            handle = stream if binary else io.TextIOWrapper(stream, encoding="utf-8")
            yield handle
            if not binary:
                handle.flush()
                handle.detach()
            if zipped is not None:
                zipped.close()
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    fsync_dir(os.path.dirname(path) or ".")


def write_json_atomic(path: str, payload, indent=None, compress: bool = False) -> None:
    """Writes `path` as strict JSON (a NaN is an error: convert with `strict_json` first) with `atomic_write`."""
    with atomic_write(path, compress=compress) as handle:
        json.dump(payload, handle, indent=indent, allow_nan=False)


def write_lines_atomic(path: str, lines, allow_nan: bool = False) -> None:
    """Writes `path` as JSON lines, one object a line (strict JSON unless `allow_nan`), with `atomic_write`."""
    with atomic_write(path) as handle:
        for line in lines:
            handle.write(json.dumps(line, allow_nan=allow_nan) + "\n")


def append_line(handle, line: dict, **dumps) -> None:
    """Appends `line` as one JSON line to an open text file and makes it durable (flushed and fsynced) before
    returning: a kill afterwards never loses it, a kill during it leaves at most a partial last line."""
    handle.write(json.dumps(line, **dumps) + "\n")
    handle.flush()
    os.fsync(handle.fileno())


def holder_name() -> str:
    return f"pid {os.getpid()} on {socket.gethostname()}"


class FolderLock:
    """An exclusive writer lock on `path` (a lock file); `acquire()` returns False when another process holds it,
    and `holder()` then names that process. `blocking=True` waits for it instead (a short critical section)."""

    def __init__(self, path: str):
        self.path = path
        self._handle = None

    def acquire(self, blocking: bool = False) -> bool:
        os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
        while True:
            handle = open(self.path, "a+")
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            except BlockingIOError:
                handle.close()
                return False
            try:
                same = os.path.samestat(os.fstat(handle.fileno()), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                handle.seek(0)
                handle.truncate()
                handle.write(holder_name() + "\n")
                handle.flush()
                self._handle = handle
                return True
            handle.close()  # the holder removed the file between our open and flock: lock the new one

    def holder(self) -> str:
        """Who holds the lock, as its holder wrote it ('an unknown process' if it has not written yet)."""
        try:
            with open(self.path, encoding="utf-8") as handle:
                return handle.read().strip() or "an unknown process"
        except FileNotFoundError:
            return "an unknown process"

    def acquire_or_raise(self, what: str) -> "FolderLock":
        """Acquires the lock, or a UserError: `what` is being written by the holder (pid, host)."""
        if not self.acquire():
            raise UserError(f"{what} is being written by {self.holder()} (it holds {self.path}); wait for it to "
                            "finish, or write to another folder")
        return self

    def release(self) -> None:
        if self._handle is None:
            return
        try:
            os.remove(self.path)
        finally:
            self._handle.close()
            self._handle = None

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
