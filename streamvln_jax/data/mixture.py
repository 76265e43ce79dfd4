"""The order in which a mixture's samples are drawn: the global element sequence every process slices its shard
from. An element is int64 [4]: (source index, the source's spec [3]). Both orders are pure functions of the
element index and the seed, so they are the same on every host and resume exactly from grain's iterator state.

    proportional   grain's MapDataset.mix of the sources, each shuffled and repeated: element i is from source k
                   with the weights' proportions (default: the sources' sizes, as the official mixture)
    task_grouped   the official order (docs/streamvln_facts.md, "Co-training data"): per epoch, each source's items
                   permuted and cut into megabatches of one global batch (the last partial one dropped), the
                   megabatches shuffled together; every optimizer step then draws from one source
    curriculum     navigation windows alone, the shortest trajectories first for `data.curriculum_steps` steps,
                   then epochs in random order (docs/training.md, "A curriculum of goal distances")
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from streamvln_jax.data.sources import SKIPPED, Source
from streamvln_jax.errors import UserError


def elements(k: int, specs: np.ndarray) -> np.ndarray:
    return np.concatenate([np.full((len(specs), 1), k, np.int64), np.asarray(specs, np.int64)], axis=1)


def proportional(sources: Sequence[Source], weights: Sequence[float], seed: int):
    """grain MapDataset of elements, endless."""
    import grain

    parts = [grain.MapDataset.source(elements(k, s.specs)).shuffle(seed=seed + k).repeat()
             for k, s in enumerate(sources)]
    if len(parts) == 1:
        return parts[0]
    sizes = [len(s.specs) for s in sources]
    return grain.MapDataset.mix(parts, [w if w > 0 else n for w, n in zip(weights, sizes)])


class TaskGroupedOrder:
    """Random-access, endless sequence of elements in task-grouped megabatches of `global_batch`."""

    def __init__(self, sources: Sequence[Source], global_batch: int, seed: int):
        self._elements = [elements(k, s.specs) for k, s in enumerate(sources)]
        self._batch, self._seed = global_batch, seed
        self.megabatches = sum(len(e) // global_batch for e in self._elements)
        if not self.megabatches:
            raise UserError(f"task-grouped mixture: no source fills one global batch of {global_batch} "
                            f"(sizes {[len(e) for e in self._elements]})")
        self.epoch_length = self.megabatches * global_batch
        self._cached: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return sys.maxsize // self.epoch_length * self.epoch_length  # endless in practice, whole epochs

    def epoch(self, e: int) -> np.ndarray:
        if self._cached is None or self._cached[0] != e:
            groups = []
            for k, els in enumerate(self._elements):
                rng = np.random.default_rng([self._seed, e, k])
                full = len(els) // self._batch * self._batch
                groups += list(els[rng.permutation(len(els))[:full]].reshape(-1, self._batch, 4))
            order = np.random.default_rng([self._seed, e]).permutation(len(groups))
            self._cached = (e, np.concatenate([groups[i] for i in order]))
        return self._cached[1]

    def __getitem__(self, index: int) -> np.ndarray:
        e, i = divmod(int(index), self.epoch_length)
        return self.epoch(e)[i]


class CurriculumOrder:
    """Random-access, endless sequence of one source's elements, easiest first: element i of the first `ramp` is
    drawn (with its own rng) uniformly from the easiest ceil(share * n) of the n elements, the share growing
    linearly from `start` at i = 0 to 1 at i = ramp; after the ramp come whole epochs, each a fresh permutation."""

    def __init__(self, elements: np.ndarray, difficulty: np.ndarray, ramp: int, start: float, seed: int):
        if len(elements) != len(difficulty):
            raise ValueError(f"{len(elements)} elements but {len(difficulty)} difficulties")
        self._elements = np.asarray(elements)
        self._easiest_first = self._elements[np.argsort(difficulty, kind="stable")]
        self._ramp, self._start, self._seed = ramp, start, seed
        self._cached: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        n = len(self._elements)
        return self._ramp + (sys.maxsize - self._ramp) // n * n  # endless in practice, whole epochs

    def eligible(self, index: int) -> int:
        """How many of the easiest elements element `index` is drawn from."""
        if index >= self._ramp:
            return len(self._elements)
        share = self._start + (1.0 - self._start) * index / self._ramp
        return max(1, math.ceil(share * len(self._elements)))

    def __getitem__(self, index: int) -> np.ndarray:
        index = int(index)
        if index < self._ramp:
            pick = np.random.default_rng([self._seed, index]).integers(self.eligible(index))
            return self._easiest_first[pick]
        e, i = divmod(index - self._ramp, len(self._elements))
        if self._cached is None or self._cached[0] != e:
            self._cached = (e, np.random.default_rng([self._seed, e]).permutation(len(self._elements)))
        return self._elements[self._cached[1][i]]


REPLACED = "replaced"  # key of the skip markers of the items a substitute stands in for


@dataclass
class MixtureBuilder:
    """grain random_map: the element's source builds it; the sample (or skip marker) is tagged with the source.

    With `substitutes` > 0 an item that cannot be built is replaced by another item of the same source, drawn
    from the element's rng (at most that many tries), so a task-grouped step stays single-source and every
    element index still yields a sample; the failed items' markers travel under REPLACED to be counted."""

    sources: Sequence[Source]
    substitutes: int = 0

    def __call__(self, element: np.ndarray, rng: np.random.Generator) -> dict:
        k = int(element[0])
        source = self.sources[k]
        sample = source(element[1:], rng)
        failed = []
        while SKIPPED in sample and len(failed) < self.substitutes:
            failed.append(sample)
            sample = source(source.specs[rng.integers(len(source.specs))], rng)
        sample["source"] = k
        sample[REPLACED] = failed
        return sample
