"""Goal distance fields on the navigable grid (docs/streamvln_facts.md, "GridWorld-CE design"): 16-neighbour Dijkstra
(8-neighbour overestimates by up to 8%), seeded at the exact goal
point, with a large sentinel where the goal is unreachable."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

UNREACHABLE = 1.0e6  # sentinel distance (m); habitat returns inf across navmesh islands

# (di, dj) and the intermediate cells a straight move must keep free (no corner cutting).
_MOVES = []
for _di, _dj in [(1, 0), (0, 1), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1)]:
    if abs(_di) + abs(_dj) == 1:
        _via = []
    elif abs(_di) == 1 and abs(_dj) == 1:
        _via = [(_di, 0), (0, _dj)]
    elif abs(_dj) == 2:
        _via = [(0, int(np.sign(_dj))), (_di, int(np.sign(_dj)))]
    else:
        _via = [(int(np.sign(_di)), 0), (int(np.sign(_di)), _dj)]
    _MOVES.append(((_di, _dj), _via))


def _shifted(mask: np.ndarray, di: int, dj: int) -> np.ndarray:
    """out[i, j] = mask[i + di, j + dj] (False outside)."""
    out = np.zeros_like(mask)
    nx, nz = mask.shape
    out[max(0, -di) : nx - max(0, di), max(0, -dj) : nz - max(0, dj)] = mask[
        max(0, di) : nx - max(0, -di), max(0, dj) : nz - max(0, -dj)
    ]
    return out


def grid_graph(navigable: np.ndarray, res: float, moves=_MOVES):
    """Symmetric sparse graph over navigable cells with straight-move edges of length |(di, dj)| * res."""
    navigable = np.asarray(navigable, bool)
    nx, nz = navigable.shape
    index = np.arange(nx * nz).reshape(nx, nz)
    rows, cols, weights = [], [], []
    for (di, dj), via in moves:
        ok = navigable & _shifted(navigable, di, dj)
        for vi, vj in via:
            ok &= _shifted(navigable, vi, vj)
        src = index[ok]
        rows.append(src)
        cols.append(src + di * nz + dj)
        weights.append(np.full(src.shape, np.hypot(di, dj) * res))
    rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    n = nx * nz + 1  # one extra node: the exact source point
    graph = coo_matrix((np.r_[weights, weights], (np.r_[rows, cols], np.r_[cols, rows])), shape=(n, n))
    return graph.tocsr()


def distance_field(navigable, origin, res, source_xz, graph=None, seed_radius: float = 0.15) -> np.ndarray:
    """Geodesic distance (m) from the point `source_xz` to every cell centre, float32 [nx, nz].

    The source connects to the navigable cell centres within `seed_radius` by their Euclidean distance, so
    values near the source are exact; unreachable cells hold UNREACHABLE."""
    navigable = np.asarray(navigable, bool)
    nx, nz = navigable.shape
    res = float(res)
    origin = np.asarray(origin, np.float64)
    graph = grid_graph(navigable, res) if graph is None else graph
    source = np.asarray(source_xz, np.float64)
    ci, cj = np.floor((source - origin) / res).astype(int)
    r = int(np.ceil(seed_radius / res)) + 1
    ii, jj = np.mgrid[ci - r : ci + r + 1, cj - r : cj + r + 1]
    inside = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < nz)
    ii, jj = ii[inside], jj[inside]
    centres = (np.stack([ii, jj], -1) + 0.5) * res + origin
    dist = np.linalg.norm(centres - source, axis=-1)
    keep = navigable[ii, jj] & (dist <= max(seed_radius, 0.75 * res))
    if not keep.any():  # source off the navigable area: connect to the nearest navigable cell around it
        cand = navigable[ii, jj]
        if cand.any():
            keep = cand & (dist <= dist[cand].min() + 1e-9)
    seeds = ii[keep] * nz + jj[keep]
    n = nx * nz + 1
    weights = np.maximum(dist[keep], 1e-7)  # a zero weight would be dropped as a sparse non-entry
    extra = coo_matrix((weights, (np.full(seeds.shape, n - 1), seeds)), shape=(n, n))
    full = (graph + extra + extra.T).tocsr()
    out = dijkstra(full, directed=False, indices=n - 1)[:-1].reshape(nx, nz)
    out[~np.isfinite(out)] = UNREACHABLE
    out[~navigable] = UNREACHABLE
    return out.astype(np.float32)


def geodesic_lookup_np(field, origin, res, xz) -> float:
    """NumPy twin of `dynamics.geodesic_lookup` (bilinear over valid cell centres, nearest cell otherwise)."""
    field = np.asarray(field)
    g = (np.asarray(xz, np.float64) - np.asarray(origin, np.float64)) / float(res) - 0.5
    i0, j0 = np.floor(g).astype(int)
    fi, fj = g - np.floor(g)
    total, weight = 0.0, 0.0
    for di, dj, w in ((0, 0, (1 - fi) * (1 - fj)), (1, 0, fi * (1 - fj)), (0, 1, (1 - fi) * fj), (1, 1, fi * fj)):
        i, j = i0 + di, j0 + dj
        if 0 <= i < field.shape[0] and 0 <= j < field.shape[1] and field[i, j] < UNREACHABLE / 2:
            total += w * field[i, j]
            weight += w
    if weight > 0:
        return total / weight
    ci, cj = np.floor((np.asarray(xz) - np.asarray(origin)) / float(res)).astype(int)
    if 0 <= ci < field.shape[0] and 0 <= cj < field.shape[1]:
        return float(field[ci, cj])
    return UNREACHABLE
