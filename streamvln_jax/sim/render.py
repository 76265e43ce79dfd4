"""First-person RGB-D of a heightfield scene, pure JAX (REFERENCE Part II §6.1 "Renderer").

Per image column, the 2-D ray is traversed exactly through the grid: the crossings of x and z grid lines are
merged by a sort, which gives every cell the ray passes with its entry and exit distance. A pixel row with
vertical slope m hits the first cell whose column rises above the ray; with g_k the slope needed to clear cell k,
that is the first k where cummax(g)_k > m, a `searchsorted` per column. Depth is planar z-depth (as Habitat's
depth sensor), in metres; the camera has zero pitch.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from streamvln_jax.sim import scene as scene_lib
from streamvln_jax.sim.geometry import forward_xz, intrinsics_values, right_xz

# Face kinds of a hit: 0 top (floor or furniture top), 1 x-facing wall, 2 z-facing wall, 3 ceiling, 4 miss.
TOP, FACE_X, FACE_Z, CEILING, MISS = range(5)
SHADE = jnp.array([1.0, 0.82, 0.66, 0.92, 0.0], jnp.float32)


def _range_cells(params, res: float) -> int:
    """Horizontal ray length in cells that covers max_depth at the widest column."""
    fx, _, cx, _ = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    a_max = max(abs(0 - cx), abs(params.width - 1 - cx)) / fx
    return int(math.ceil(params.max_depth * math.sqrt(1 + a_max**2) / res)) + 2


def _column_rays(params, yaw):
    """Unit horizontal world directions [W, 2] and planar factors [W] (planar depth = distance * factor)."""
    fx, _, cx, _ = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    a = (jnp.arange(params.width, dtype=jnp.float32) - cx) / fx
    d = forward_xz(yaw)[None, :] + a[:, None] * right_xz(yaw)[None, :]
    norm = jnp.sqrt(1.0 + a * a)
    return d / norm[:, None], 1.0 / norm


def _traverse(cell_xz, direction, n: int):
    """Exact grid traversal of one ray from `cell_xz` (position in cell units), n line crossings per axis.

    Both axes cross evenly spaced grid lines, so each crossing's rank in the merged order is its index plus the
    number of the other axis's crossings before it, a closed form: the merge is a scatter, not a sort.
    Returns (s [2n+1] segment start distances in cells, 0 first; ci, cj [2n+1] cell of each segment; kind [2n+1]
    the face crossed to enter it, FACE_X / FACE_Z, TOP for the first)."""
    k = jnp.arange(n, dtype=jnp.float32)
    sign = jnp.where(direction >= 0, 1.0, -1.0)
    mag = jnp.maximum(jnp.abs(direction), 1e-7)
    base = jnp.floor(cell_xz)
    first = jnp.where(direction >= 0, base + 1.0 - cell_xz, cell_xz - base)  # distance (cells) to the first line
    s = (first[:, None] + k[None, :]) / mag[:, None]  # [2, n] crossing distances along the ray
    # rank of x-crossing k among z-crossings: #{l : s_z[l] < s_x[k]}, and symmetrically (ties: x first)
    before_x = jnp.clip(jnp.floor(s[0] * mag[1] - first[1]) + 1, 0, n)
    before_z = jnp.clip(jnp.ceil(s[1] * mag[0] - first[0]), 0, n)
    rank_x = (k + before_x).astype(jnp.int32)
    rank_z = (k + before_z).astype(jnp.int32)
    s_sorted = jnp.zeros(2 * n).at[rank_x].set(s[0], mode="drop").at[rank_z].set(s[1], mode="drop")
    x_step = jnp.zeros(2 * n, bool).at[rank_x].set(True, mode="drop")
    ci = base[0].astype(jnp.int32) + sign[0].astype(jnp.int32) * jnp.cumsum(x_step, dtype=jnp.int32)
    cj = base[1].astype(jnp.int32) + sign[1].astype(jnp.int32) * jnp.cumsum(~x_step, dtype=jnp.int32)
    ci = jnp.concatenate([base[0:1].astype(jnp.int32), ci])
    cj = jnp.concatenate([base[1:2].astype(jnp.int32), cj])
    starts = jnp.concatenate([jnp.zeros(1), s_sorted])
    kind = jnp.concatenate([jnp.array([TOP]), jnp.where(x_step, FACE_X, FACE_Z)]).astype(jnp.int32)
    return starts, ci, cj, kind


def _gather(grid, ci, cj, outside):
    nx, nz = grid.shape
    inside = (ci >= 0) & (ci < nx) & (cj >= 0) & (cj < nz)
    return jnp.where(inside, grid[jnp.clip(ci, 0, nx - 1), jnp.clip(cj, 0, nz - 1)], outside)


def _hash(a, b, c=0):
    """Cheap integer hash -> [0, 1) for procedural textures."""
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(jnp.float32) / 65536.0


def _texture(kind, material_kind, wx, wy, wz, face):
    """Brightness multiplier of a procedural texture at world point (wx, wy, wz) (y above the floor)."""
    u = jnp.where(face == FACE_X, wz, wx)
    tile = ((jnp.floor(wx / 0.5) + jnp.floor(wz / 0.5)) % 2) * 0.12 + 0.88
    grout = jnp.where((jnp.abs(wx / 0.5 - jnp.round(wx / 0.5)) < 0.03) | (jnp.abs(wz / 0.5 - jnp.round(wz / 0.5)) < 0.03), 0.7, 1.0)
    plank = jnp.floor(wx / 0.18).astype(jnp.int32)
    wood = 0.8 + 0.25 * _hash(plank, jnp.floor(wz / 1.2 + plank * 0.37).astype(jnp.int32))
    carpet = 0.9 + 0.1 * _hash(jnp.floor(wx / 0.05).astype(jnp.int32), jnp.floor(wz / 0.05).astype(jnp.int32))
    wall = (0.93 + 0.07 * _hash(jnp.floor(u / 0.1).astype(jnp.int32), jnp.floor(wy / 0.1).astype(jnp.int32)))
    wall = jnp.where(wy < 0.1, 0.55, wall)  # skirting board
    furniture = 0.9 + 0.1 * _hash(jnp.floor(u / 0.2).astype(jnp.int32), jnp.floor(wy / 0.2).astype(jnp.int32), 7)
    by_kind = jnp.stack([tile * grout, wood, carpet, wall, furniture])
    return jnp.take_along_axis(by_kind, material_kind[None], axis=0)[0]


def render(params, scene, position, yaw):
    """RGB uint8 [H, W, 3] and planar depth in metres float32 [H, W, 1] (clipped to max_depth) from the agent at
    `position` (x, y, z) facing `yaw`; the camera is `params.camera_height` above the floor."""
    H, W = params.height, params.width
    res = scene.res
    n = _range_cells(params, scene_lib.RESOLUTION)
    cam_h = jnp.float32(params.camera_height)
    directions, planar = _column_rays(params, yaw)
    cell_xz = (jnp.stack([position[0], position[2]]) - scene.origin) / res

    starts, ci, cj, kind = jax.vmap(lambda d: _traverse(cell_xz, d, n))(directions)  # [W, K]
    t_in = starts * res * planar[:, None]  # planar depth at each cell entry
    t_out = jnp.concatenate([t_in[:, 1:], jnp.full((W, 1), jnp.inf)], axis=1)
    h = _gather(scene.height, ci, cj, scene.ceiling)
    h = jnp.where(starts > n - 2, -1e9, h)  # past the traversed range: never hit (only beyond max_depth)
    g = jnp.where(h < cam_h, (h - cam_h) / t_out, (h - cam_h) / jnp.maximum(t_in, 1e-6))
    G = jax.lax.cummax(g, axis=1)

    _, _, _, cy = intrinsics_values(H, W, params.hfov, params.squash_from)
    fy = intrinsics_values(H, W, params.hfov, params.squash_from)[1]
    m = -(jnp.arange(H, dtype=jnp.float32) - cy) / fy  # vertical slope per unit planar depth, per row
    # first cell with G > m (G is non-decreasing): a binary search per pixel, vectorised over the image
    idx = jax.vmap(lambda col: jnp.searchsorted(col, m, side="right", method="scan"))(G).T  # [H, W]
    K = G.shape[1]
    hit = idx < K
    idx_c = jnp.minimum(idx, K - 1)
    take = lambda a: jnp.take_along_axis(a.T, idx_c, axis=0)  # noqa: E731  [W, K] -> [H, W]
    h_hit, t_hit, kind_hit = take(h), take(t_in), take(kind)
    ci_hit, cj_hit = take(ci), take(cj)
    mm = m[:, None]
    top_t = (h_hit - cam_h) / jnp.where(mm < 0, mm, -1e-9)
    on_top = (mm < 0) & (top_t > t_hit)
    depth = jnp.where(on_top, top_t, t_hit)
    face = jnp.where(on_top, TOP, kind_hit)
    ceiling_t = jnp.where(mm > 0, (scene.ceiling - cam_h) / jnp.where(mm > 0, mm, 1.0), jnp.inf)
    to_ceiling = ceiling_t < jnp.where(hit, depth, jnp.inf)
    depth = jnp.where(to_ceiling, ceiling_t, jnp.where(hit, depth, jnp.inf))
    face = jnp.where(to_ceiling, CEILING, jnp.where(hit, face, MISS))

    material = jnp.where(face == CEILING, scene_lib.CEILING_MATERIAL, _gather(scene.material, ci_hit, cj_hit, scene_lib.FIRST_WALL))
    rgb = _shade(params, scene, position, yaw, directions, planar, depth, face, material, mm, cam_h)
    depth_m = jnp.clip(depth, 0.0, params.max_depth)
    return rgb, depth_m[..., None].astype(jnp.float32)


def _shade(params, scene, position, yaw, directions, planar, depth, face, material, mm, cam_h):
    finite = jnp.where(jnp.isfinite(depth), depth, params.max_depth)
    dist = finite / planar[None, :]
    wx = position[0] + dist * directions[None, :, 0]
    wz = position[2] + dist * directions[None, :, 1]
    wy = cam_h + mm * finite
    palette = jnp.asarray(scene_lib.MATERIAL_RGB)
    kinds = jnp.asarray(scene_lib.MATERIAL_KIND)
    base = palette[material]
    tex = _texture(face, kinds[material], wx, wy, wz, face)
    light = SHADE[face] * tex * (1.0 - 0.035 * jnp.minimum(finite, 10.0))
    rgb = base * light[..., None]
    return jnp.clip(rgb, 0, 255).astype(jnp.uint8)
