"""Voxel-based 3D spatial pruning (the paper's Algorithm 1,
docs/streamvln_facts.md, "Voxel pruning"), with static shapes.

`token_voxel_ids` back-projects one depth sample per visual token through the intrinsics and the camera-to-world
pose and hashes its voxel into one int32; `voxel_prune_mask` is Algorithm 1 as a sort (no loops over tokens).
Depth, intrinsics and poses stay float32 end to end (the official eval casts them to bf16,
docs/streamvln_facts.md, "Camera, pose and intrinsics").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.config import DEPTH_REDUCTIONS

AXIS_BITS = 10  # per axis: voxel cells in [-2^9, 2^9) are packed collision-free into 30 bits
AXIS_HALF = 1 << (AXIS_BITS - 1)
REDUCTIONS = DEPTH_REDUCTIONS  # agent.depth_reduce, checked when a config loads


def valid_depth(depth: jax.Array, max_depth: float, min_depth: float = 0.0) -> jax.Array:
    """A reading is a surface when it is finite and strictly inside (min_depth, max_depth): the sensor's clip
    values themselves mean nothing within range (docs/streamvln_facts.md, "Depth sensor")."""
    return jnp.isfinite(depth) & (depth > min_depth) & (depth < max_depth)


def _cell_pixels(size: int, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices [cells, widest] of each token cell along one axis (cell k covers [k*size/cells,
    (k+1)*size/cells)), and which entries are real (cells need not divide size: 384/14 = 27.43 px)."""
    edges = np.floor(np.arange(cells + 1) * size / cells).astype(np.int64)
    widest = int(np.max(np.diff(edges)))
    idx = edges[:-1, None] + np.arange(widest)[None, :]
    return np.minimum(idx, size - 1), idx < edges[1:, None]


def token_depth(depth: jax.Array, grid: tuple[int, int], reduce: str, max_depth: float, min_depth: float = 0.0):
    """depth [T, H, W] metres -> (depth per token [T, gh, gw], valid [T, gh, gw]).

    "center": the pixel nearest the cell centre; "median"/"mean": over the valid pixels of the cell."""
    if reduce not in REDUCTIONS:
        raise ValueError(f"depth_reduce must be one of {REDUCTIONS}, got {reduce!r}")
    t, h, w = depth.shape
    gh, gw = grid
    if h < gh or w < gw:
        raise ValueError(f"depth of size {h}x{w} is smaller than the token grid {gh}x{gw}")
    depth = depth.astype(jnp.float32)
    if reduce == "center":
        rows = np.minimum(np.floor((np.arange(gh) + 0.5) * h / gh), h - 1).astype(np.int32)
        cols = np.minimum(np.floor((np.arange(gw) + 0.5) * w / gw), w - 1).astype(np.int32)
        d = depth[:, rows][:, :, cols]
        return d, valid_depth(d, max_depth, min_depth)
    ri, rm = _cell_pixels(h, gh)
    ci, cm = _cell_pixels(w, gw)
    patches = depth[:, ri][:, :, :, ci]  # [T, gh, rh, gw, cw]
    inside = (rm[:, :, None, None] & cm[None, None, :, :])[None]
    ok = valid_depth(patches, max_depth, min_depth) & inside
    values = jnp.where(ok, patches, jnp.nan)
    values = jnp.moveaxis(values, 3, 2).reshape(t, gh, gw, -1)
    any_ok = jnp.moveaxis(ok, 3, 2).reshape(t, gh, gw, -1).any(-1)
    d = jnp.nanmedian(values, axis=-1) if reduce == "median" else jnp.nanmean(values, axis=-1)
    return jnp.where(any_ok, d, 0.0), any_ok


def token_pixel_centres(h: int, w: int, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (u, v) [gh, gw] of the token cell centres (pixel centres at integers)."""
    gh, gw = grid
    u = (np.arange(gw) + 0.5) * w / gw - 0.5
    v = (np.arange(gh) + 0.5) * h / gh - 0.5
    uu, vv = np.meshgrid(u, v)
    return uu.astype(np.float32), vv.astype(np.float32)


def back_project(d: jax.Array, u, v, intrinsics: jax.Array, pose: jax.Array) -> jax.Array:
    """Planar z-depth d [T, gh, gw] at pixels (u, v) -> world points [T, gh, gw, 3]
    (docs/streamvln_facts.md, "Camera, pose and intrinsics": the sensor reports z-depth, so the camera point is
    ((u-cx)/fx d, (v-cy)/fy d, d) in OpenCV axes)."""
    k = intrinsics.astype(jnp.float32)
    fx, fy, cx, cy = (k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2])
    x = (u[None] - cx[:, None, None]) / fx[:, None, None] * d
    y = (v[None] - cy[:, None, None]) / fy[:, None, None] * d
    cam = jnp.stack([x, y, d], axis=-1)
    pose = pose.astype(jnp.float32)
    rot, trans = pose[:, :3, :3], pose[:, :3, 3]
    return jnp.einsum("tij,tabj->tabi", rot, cam, precision="highest") + trans[:, None, None, :]


def hash_voxels(points: jax.Array, voxel_size: float) -> jax.Array:
    """World points [..., 3] -> int32 ids >= 0, or -1 where a cell index leaves [-2^9, 2^9) on some axis
    (marked invalid rather than colliding)."""
    cells = jnp.floor(points / jnp.float32(voxel_size))
    in_range = jnp.all((cells >= -AXIS_HALF) & (cells < AXIS_HALF), axis=-1)
    c = (jnp.clip(cells, -AXIS_HALF, AXIS_HALF - 1) + AXIS_HALF).astype(jnp.int32)
    packed = (c[..., 0] << (2 * AXIS_BITS)) | (c[..., 1] << AXIS_BITS) | c[..., 2]
    return jnp.where(in_range, packed, -1)


@functools.partial(jax.jit, static_argnames=("voxel_size", "grid", "reduce", "max_depth", "min_depth"))
def token_voxel_ids(depth: jax.Array, intrinsics: jax.Array, pose: jax.Array, voxel_size: float,
                    grid: tuple[int, int] = (14, 14), reduce: str = "center", max_depth: float = 10.0,
                    min_depth: float = 0.0) -> jax.Array:
    """One voxel id per visual token: depth [T, H, W] float32 metres (planar z-depth), intrinsics [T, 4, 4] of the
    image as given (fx' != fy' after the squash, docs/streamvln_facts.md, "Camera, pose and intrinsics"), pose [T, 4, 4]
    camera-to-world with OpenCV camera axes (x right, y down, z forward). Returns int32 [T, gh, gw], -1 where the depth
    is invalid (NaN, <= min_depth, >= max_depth) or the voxel is outside [-2^9, 2^9) cells on an axis (±102 m at
    0.2 m voxels)."""
    t, h, w = depth.shape
    if intrinsics.shape != (t, 4, 4) or pose.shape != (t, 4, 4):
        raise ValueError(f"intrinsics and pose must be [{t}, 4, 4], got {intrinsics.shape} and {pose.shape}")
    d, ok = token_depth(depth, tuple(grid), reduce, max_depth, min_depth)
    u, v = token_pixel_centres(h, w, tuple(grid))
    ids = hash_voxels(back_project(d, u, v, intrinsics, pose), voxel_size)
    return jnp.where(ok, ids, -1)


def voxel_prune_mask(voxel_ids: jax.Array, stride: int, threshold: float) -> jax.Array:
    """Algorithm 1 (docs/streamvln_facts.md, "Voxel pruning"), exactly:
    voxel_ids int [T, gh, gw] (negative = invalid) -> keep mask bool.

    Tokens are visited in (t, x, y) order; a token replaces the stored one of its (t // stride, voxel) only when
    its frame is strictly newer, so the newest frame wins and, inside that frame, the first token in raster order.
    Then every frame keeping fewer than threshold * gh * gw tokens is dropped. One stable sort; vmaps over rows."""
    t, gh, gw = voxel_ids.shape
    n = gh * gw
    ids = voxel_ids.reshape(-1).astype(jnp.int32)
    frame = jnp.repeat(jnp.arange(t, dtype=jnp.int32), n)
    valid = ids >= 0
    group = jnp.where(valid, frame // stride, t)  # invalid tokens sort after every group
    # Primary key group, then voxel, then newest frame first, then raster order within the frame.
    order = jnp.lexsort((jnp.arange(t * n, dtype=jnp.int32), -frame, jnp.where(valid, ids, 0), group))
    g, v = group[order], ids[order]
    first = jnp.concatenate([jnp.ones((1,), bool), (g[1:] != g[:-1]) | (v[1:] != v[:-1])])
    winner = jnp.zeros((t * n,), bool).at[order].set(first & valid[order])
    keep = winner.reshape(t, n)
    enough = keep.sum(axis=1) >= threshold * n  # Algorithm 1: sum < theta * H * W drops the frame
    return (keep & enough[:, None]).reshape(t, gh, gw)
