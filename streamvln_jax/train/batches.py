"""Batches whose shapes every process agrees on (multi-host training).

Each process builds its own rows of a step's global batch, and its collate picks the length bucket from its own
longest sample; two processes with different buckets would build global arrays of different shapes, run
different programs and deadlock or abort in the first mismatched collective. `AgreedShapes` wraps a process's
batch iterator: it draws `lookahead` batches, all-gathers their shapes (one small collective per `lookahead`
steps, not one per step, so the host rarely waits for the device) and pads every batch to the largest shape any
process has for that step. A step's agreed shape depends only on that step's batches, so resuming at any step
gives the shapes of the uninterrupted run.

It is checkpointable like the iterator it wraps: the saved state is the wrapped iterator's state before the first
batch not yet handed out (read-ahead batches are drawn again after a resume).
"""

from __future__ import annotations

import json
from typing import Callable, Iterator

import numpy as np

from streamvln_jax.data.pipeline import pad_batch
from streamvln_jax.errors import UserError


def _allgather(local: np.ndarray) -> np.ndarray:
    """[processes, *local.shape]: every process's `local` (a collective: every process must call it)."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(local))


def _encode(state) -> bytes:
    return state if isinstance(state, bytes) else json.dumps(state, indent=4).encode()


class AgreedShapes:
    """Iterator of batches (dicts of numpy arrays) padded to the per-step maximum shape over all processes."""

    def __init__(self, iterator: Iterator[dict], pad_id: int | None, lookahead: int = 4,
                 allgather: Callable[[np.ndarray], np.ndarray] = _allgather):
        if not (hasattr(iterator, "get_state") and hasattr(iterator, "set_state")):
            raise UserError("the data iterator must be checkpointable (get_state / set_state), like grain's")
        self._it = iterator
        self._pad_id = pad_id  # None: the batches must already agree (fixed-shape sources)
        self._lookahead = max(1, lookahead)
        self._allgather = allgather
        self._buffer: list[tuple[bytes, dict]] = []  # (wrapped state before the batch, agreed batch)

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if not self._buffer:
            self._fill()
        return self._buffer.pop(0)[1]

    def _fill(self) -> None:
        drawn = []
        for _ in range(self._lookahead):
            state = _encode(self._it.get_state())  # a snapshot, not a live object
            drawn.append((state, next(self._it)))
        keys = sorted(drawn[0][1])
        for _, batch in drawn:
            if sorted(batch) != keys:
                raise UserError(f"data iterator: batches with different keys ({sorted(batch)} vs {keys})")
        local = np.asarray([[d for k in keys for d in (batch[k].ndim, *batch[k].shape)] for _, batch in drawn],
                           np.int64)
        gathered = self._allgather(local)  # [processes, lookahead, dims]
        self._check_ranks(gathered, local, keys)
        agreed = gathered.max(axis=0)
        for (state, batch), dims in zip(drawn, agreed):
            shapes = self._shapes(keys, dims)
            if self._pad_id is None and any(shapes[k] != batch[k].shape for k in keys):
                raise UserError(f"processes disagree on the batch shapes ({ {k: batch[k].shape for k in keys} } "
                                f"here, {shapes} elsewhere) and the data source gives no pad id to pad them")
            self._buffer.append((state, pad_batch(batch, shapes, self._pad_id)))

    @staticmethod
    def _shapes(keys: list[str], dims: np.ndarray) -> dict[str, tuple[int, ...]]:
        shapes, pos = {}, 0
        for k in keys:
            ndim = int(dims[pos])
            shapes[k] = tuple(int(d) for d in dims[pos + 1:pos + 1 + ndim])
            pos += 1 + ndim
        return shapes

    def _check_ranks(self, gathered: np.ndarray, local: np.ndarray, keys: list[str]) -> None:
        """Shapes may differ in sizes (padded), never in rank or batch size: those are different programs."""
        for p in gathered:
            if p.shape != local.shape:
                raise UserError("processes drew batches with a different number of dims")
            for step_dims, mine in zip(p, local):
                theirs, ours = self._shapes(keys, step_dims), self._shapes(keys, mine)
                for k in keys:
                    if len(theirs[k]) != len(ours[k]) or theirs[k][0] != ours[k][0]:
                        raise UserError(f"batch key {k!r}: shape {ours[k]} here but {theirs[k]} on another "
                                        "process (the per-process batch size and ranks must be equal)")

    def get_state(self) -> bytes:
        """JSON bytes (grain's orbax handler saves a non-grain iterator's state as text; the text is what grain
        writes for the wrapped iterator itself)."""
        return self._buffer[0][0] if self._buffer else _encode(self._it.get_state())

    def set_state(self, state: bytes | str | dict) -> None:
        self._buffer.clear()
        if isinstance(state, (bytes, str)) and not isinstance(self._it.get_state(), (bytes, str)):
            state = json.loads(state)
        self._it.set_state(state)

    def start_prefetch(self) -> None:  # called by grain's orbax restore handler
        if hasattr(self._it, "start_prefetch"):
            self._it.start_prefetch()
