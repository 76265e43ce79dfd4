"""Which items of a source a mixture uses (docs/streamvln_facts.md, "Co-training data"): the official config's
selection strings, made deterministic.

    all             every item
    first:N         the first N items          N: a count, or a percentage "P%" of the items (rounded up)
    end:N           the last N items
    random:N        N items drawn without replacement, seeded: the same subset on every host and every run

Keyword subsets keep the items whose lower-cased key (a video path) contains any keyword; they apply before the
selection. Files of a folder are ordered numerically (docs_shard_2 before docs_shard_10), not by plain name order.
"""

from __future__ import annotations

import math
import os
import re
import zlib
from typing import Callable, Sequence, TypeVar

import numpy as np

from streamvln_jax.errors import UserError

T = TypeVar("T")
STRATEGIES = ("first", "end", "random")


def selection_count(spec: str, total: int, where: str) -> int:
    """How many of `total` items `spec` keeps ("all" keeps all)."""
    if spec == "all":
        return total
    strategy, sep, number = spec.partition(":")
    if not sep or strategy not in STRATEGIES:
        raise UserError(f"{where}: selection {spec!r} must be all, first:N, end:N or random:N (N a count or P%)")
    try:
        if number.endswith("%"):
            percent = float(number[:-1])
            if not 0 < percent <= 100:
                raise ValueError
            return min(total, math.ceil(percent * total / 100))
        count = int(number)
    except ValueError:
        raise UserError(f"{where}: selection {spec!r}: N must be a positive count or a percentage in (0, 100]") \
            from None
    if count <= 0:
        raise UserError(f"{where}: selection {spec!r}: N must be positive")
    return min(total, count)


def select(items: Sequence[T], spec: str, seed: int, where: str, keywords: Sequence[str] = (),
           key: Callable[[T], str] = str) -> list[T]:
    """The selected items, in their original order. `random:N` draws from a generator seeded by `seed` and
    `where` (two sources with the same seed draw independent subsets)."""
    items = list(items)
    if keywords:
        wanted = [k.lower() for k in keywords]
        items = [it for it in items if any(k in key(it).lower() for k in wanted)]
    n = selection_count(spec, len(items), where)
    if spec == "all" or spec.startswith("first:"):
        return items[:n]
    if spec.startswith("end:"):
        return items[len(items) - n:]
    rng = np.random.default_rng([seed, zlib.crc32(where.encode())])
    keep = np.sort(rng.permutation(len(items))[:n])
    return [items[i] for i in keep]


def natural_key(name: str) -> tuple:
    """Sort key comparing digit runs as numbers: shard_2 < shard_10."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name))


def list_documents(folder: str, extensions: Sequence[str] = (".jsonl", ".json")) -> list[str]:
    """The document files of a folder in numeric name order."""
    try:
        names = [n for n in os.listdir(folder) if n.endswith(tuple(extensions))]
    except OSError as e:
        raise UserError(f"{folder}: cannot list the folder ({e})") from None
    return [os.path.join(folder, n) for n in sorted(names, key=natural_key)]
