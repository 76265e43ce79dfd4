"""First-person RGB-D of a heightfield scene, pure JAX (docs/streamvln_facts.md, "GridWorld-CE design").

Per image column the 2-D ray is traversed exactly through the grid. Its cells are the start cell plus one cell
entered at each crossing of an x or a z grid line; crossing k of one axis is preceded by a closed-form number b_k
of the other axis's crossings, so every crossing's entered cell, distance and merged rank are elementwise
formulas (no sort, no scatter). A pixel row with vertical slope m hits the first cell (in ray order) whose column
rises above the ray; with g the slope needed to clear a cell and G its running max in ray order, the hit is the
first cell with G > m. Rather than a binary search per pixel, each cell's G is turned into the number of rows
c = #{v : m_v >= G} it does not block (a closed form: m is linear in v), and a histogram of c over the column's
cells, cumulated over rows, gives for every row how many cells precede its hit. Depth is planar z-depth (as
Habitat's depth sensor), in metres; the camera has zero pitch.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.sim import scene as scene_lib
from streamvln_jax.sim.geometry import forward_xz, right_xz
from streamvln_jax.vlnce.camera import intrinsics_values

# Face kinds of a hit: 0 top (floor or furniture top), 1 x-facing wall, 2 z-facing wall, 3 ceiling, 4 miss.
TOP, FACE_X, FACE_Z, CEILING, MISS = range(5)
SHADE_VALUES = (1.0, 0.82, 0.66, 0.92, 0.0)
_X_COUNT = 1 << 16  # histogram packing: low 16 bits count all cells, high bits count x-crossing cells


def _range_cells(params, res: float) -> int:
    """Horizontal ray length in cells that covers max_depth at the widest column."""
    fx, _, cx, _ = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    a_max = max(abs(0 - cx), abs(params.width - 1 - cx)) / fx
    return math.ceil(params.max_depth * math.sqrt(1 + a_max**2) / res) + 2


def _column_rays(params, yaw):
    """Unit horizontal world directions [W, 2] and planar factors [W] (planar depth = distance * factor)."""
    fx, _, cx, _ = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    a = (jnp.arange(params.width, dtype=jnp.float32) - cx) / fx
    d = forward_xz(yaw)[None, :] + a[:, None] * right_xz(yaw)[None, :]
    norm = jnp.sqrt(1.0 + a * a)
    return d / norm[:, None], 1.0 / norm


def _row_slopes(params):
    """Vertical slope per unit planar depth of each pixel row [H] (decreasing down the image)."""
    _, fy, _, cy = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    return -(jnp.arange(params.height, dtype=jnp.float32) - cy) / fy


class _Rays:
    """Per-column traversal constants, each [W, 1] so they broadcast against crossing indices [W, n] or [H, W]
    (the latter after `.T`). Axis 0 is world x, axis 1 world z; distances are in cells along the ray."""

    def __init__(self, cell_xz, directions):
        self.sign = jnp.where(directions >= 0, 1, -1).astype(jnp.int32)
        self.mag = jnp.maximum(jnp.abs(directions), 1e-7)
        base = jnp.floor(cell_xz)[None, :]
        self.first = jnp.where(directions >= 0, base + 1.0 - cell_xz, cell_xz - base)  # to the first line
        self.base = jnp.broadcast_to(base.astype(jnp.int32), directions.shape)

    def col(self, name, axis):
        return getattr(self, name)[:, axis : axis + 1]


def _crossing(rays, axis, k, n):
    """Crossing k (float index array) of grid lines of `axis`: its distance and the number of the other axis's
    crossings before it in ray order (clipped to [0, n]; on a tie the z crossing comes first)."""
    other = 1 - axis
    s = (rays.col("first", axis) + k) / rays.col("mag", axis)
    scaled = s * rays.col("mag", other) - rays.col("first", other)
    before = jnp.floor(scaled) + 1 if axis == 0 else jnp.ceil(scaled)
    return s, jnp.clip(before, 0, n)


def _entered_cell(rays, axis, k_int, before_int):
    """Cell (ci, cj) entered by crossing k of `axis`, preceded by `before` crossings of the other axis."""
    own = rays.col("base", axis) + rays.col("sign", axis) * (k_int + 1)
    other = rays.col("base", 1 - axis) + rays.col("sign", 1 - axis) * before_int
    return (own, other) if axis == 0 else (other, own)


def _gather(grid, ci, cj, outside):
    nx, nz = grid.shape
    inside = (ci >= 0) & (ci < nx) & (cj >= 0) & (cj < nz)
    return jnp.where(inside, grid[jnp.clip(ci, 0, nx - 1), jnp.clip(cj, 0, nz - 1)], outside)


def _column_height(scene, ci, cj, s, n):
    h = _gather(scene.height, ci, cj, scene.ceiling)
    return jnp.where(s > n - 2, -1e9, h)  # past the traversed range: never hit (only beyond max_depth)


def _clearing_slope(h, t_in, t_out, cam_h):
    """Slope a row needs to pass over a cell of height h occupying planar depths [t_in, t_out)."""
    return jnp.where(h < cam_h, (h - cam_h) / t_out, (h - cam_h) / jnp.maximum(t_in, 1e-6))


def _axis_slopes(rays, scene, axis, n, res, planar, cam_h):
    """For all n crossings of `axis` per column: clearing slope g [W, n] and the crossing counts `before`."""
    k = jnp.arange(n, dtype=jnp.float32)[None, :]
    s, before = _crossing(rays, axis, k, n)
    s_other, _ = _crossing(rays, 1 - axis, before, n)  # the other axis's first crossing not before this one
    # the next cell in ray order is entered by our next crossing unless an other-axis crossing comes first
    next_own = jnp.concatenate([before[:, 1:] == before[:, :-1], jnp.zeros_like(before[:, :1], bool)], axis=1)
    s_own_next = jnp.concatenate([s[:, 1:], jnp.zeros_like(s[:, :1])], axis=1)
    s_next = jnp.where(next_own, s_own_next, jnp.where(before < n, s_other, jnp.inf))
    ci, cj = _entered_cell(rays, axis, jnp.arange(n, dtype=jnp.int32)[None, :], before.astype(jnp.int32))
    h = _column_height(scene, ci, cj, s, n)
    t_in = s * res * planar
    t_out = jnp.where(jnp.isinf(s_next), jnp.inf, s_next * res * planar)
    return _clearing_slope(h, t_in, t_out, cam_h), before.astype(jnp.int32)


def _rows_unblocked(G, m, fy, cy):
    """#{v : m_v >= G} for each running-max slope G: the closed form v <= cy - G*fy, corrected by one row either
    way so that it agrees exactly with comparisons against the float32 slopes m."""
    H = m.shape[0]
    slope = lambda v: -(v.astype(jnp.float32) - cy) / fy
    c = jnp.floor(jnp.clip(cy - G * fy, -1.0, H)).astype(jnp.int32) + 1
    c = jnp.clip(c, 0, H)
    c = jnp.where((c > 0) & (slope(c - 1) < G), c - 1, c)
    return jnp.where((c < H) & (slope(c) >= G), c + 1, c)


def _running(op, x):
    """Inclusive running `op` (max or add: exact, so order-free) down axis 0. A scan over rows is ~4x faster on
    XLA CPU than lax.cummax / jnp.cumsum, which lower to log-depth window reductions."""
    step = lambda acc, row: (op(acc, row),) * 2
    return jnp.concatenate([x[:1], jax.lax.scan(step, x[0], x[1:])[1]])


def _first_hits(params, scene, rays, planar, n, cam_h):
    """Per pixel [H, W]: how many cells precede the hit in ray order in total and among x crossings."""
    H, W = params.height, params.width
    res = scene.res
    gx, bx = _axis_slopes(rays, scene, 0, n, res, planar, cam_h)
    gz, bz = _axis_slopes(rays, scene, 1, n, res, planar, cam_h)
    # start cell: planar depths [0, first crossing)
    first_is_x = bx[:, :1] == 0
    s_first = jnp.where(first_is_x, _crossing(rays, 0, 0.0, n)[0], _crossing(rays, 1, 0.0, n)[0])
    h0 = _column_height(scene, rays.base[:, :1], rays.base[:, 1:], jnp.zeros_like(s_first), n)
    g0 = _clearing_slope(h0, jnp.zeros_like(s_first) * res * planar, s_first * res * planar, cam_h)
    # running max in ray order: crossing k of one axis follows `before_k` crossings of the other
    Gx, Gz = _running(jnp.maximum, gx.T).T, _running(jnp.maximum, gz.T).T
    pad = jnp.full((W, 1), -jnp.inf, jnp.float32)
    Gx_merged = jnp.maximum(jnp.maximum(Gx, jnp.take_along_axis(jnp.concatenate([pad, Gz], 1), bx, 1)), g0)
    Gz_merged = jnp.maximum(jnp.maximum(Gz, jnp.take_along_axis(jnp.concatenate([pad, Gx], 1), bz, 1)), g0)
    _, fy, _, cy = intrinsics_values(H, W, params.hfov, params.squash_from)
    m = _row_slopes(params)
    G = jnp.concatenate([g0, Gx_merged, Gz_merged], axis=1)  # [W, 2n+1]
    rows = _rows_unblocked(G, m, fy, cy)
    weight = jnp.concatenate([jnp.ones((W, 1), jnp.int32), jnp.full((W, n), 1 + _X_COUNT, jnp.int32), jnp.ones((W, n), jnp.int32)], 1)
    cols = jnp.broadcast_to(jnp.arange(W, dtype=jnp.int32)[:, None], rows.shape)
    hist = jnp.zeros((H, W), jnp.int32).at[rows, cols].add(weight, mode="drop")  # rows == H: blocks no row
    blocking = _running(jnp.add, hist)  # per row v: the cells with m_v < G, i.e. the hit and all after it
    before_all = (2 * n + 1) - (blocking & (_X_COUNT - 1))
    before_x = n - (blocking >> 16)
    return before_all, before_x, m


def render(params, scene, position, yaw):
    """RGB uint8 [H, W, 3] and planar depth in metres float32 [H, W, 1] (clipped to [min_depth, max_depth]) from
    the agent at `position` (x, y, z) facing `yaw`; the camera is `params.camera_height` above the floor.

    On CPU a vmapped render runs frame by frame (lax.map), so one frame's [H, W] intermediates stay in cache;
    a batched render there is memory-bound and was slower per frame than one frame at a time."""
    if jax.default_backend() != "cpu":
        return _render_frame(params, scene, position, yaw)
    # only the fields the renderer reads, so a batched map does not slice the rest of the scene every frame
    needed = _RenderScene(scene.height, scene.material, scene.ceiling, scene.origin, scene.res)
    return _frame_by_frame(params)(needed, position, yaw)


class _RenderScene(NamedTuple):
    height: jax.Array
    material: jax.Array
    ceiling: jax.Array
    origin: jax.Array
    res: jax.Array


@functools.lru_cache(maxsize=None)
def _frame_by_frame(params):
    @jax.custom_batching.custom_vmap
    def render_one(scene, position, yaw):
        return _render_frame(params, scene, position, yaw)

    @render_one.def_vmap
    def render_batch(axis_size, in_batched, scene, position, yaw):
        args = (scene, position, yaw)
        leaves, tree = jax.tree_util.tree_flatten(args)
        flags = jax.tree_util.tree_leaves(in_batched)
        batched = [leaf for leaf, b in zip(leaves, flags) if b]

        def one(frame_leaves):
            it = iter(frame_leaves)
            return render_one(*jax.tree_util.tree_unflatten(tree, [next(it) if b else leaf for leaf, b in zip(leaves, flags)]))

        return jax.lax.map(one, batched), (True, True)

    return render_one


def _surface(scene, h_hit, t_hit, kind_hit, hit, mm, cam_h):
    """(depth, face kind) of each pixel from its ray's first blocking cell: the cell's top where the ray meets it
    above the wall face, the ceiling where that is nearer, MISS where nothing is hit."""
    top_t = (h_hit - cam_h) / jnp.where(mm < 0, mm, -1e-9)
    on_top = (mm < 0) & (top_t > t_hit)
    depth = jnp.where(on_top, top_t, t_hit)
    face = jnp.where(on_top, TOP, kind_hit)
    ceiling_t = jnp.where(mm > 0, (scene.ceiling - cam_h) / jnp.where(mm > 0, mm, 1.0), jnp.inf)
    to_ceiling = ceiling_t < jnp.where(hit, depth, jnp.inf)
    depth = jnp.where(to_ceiling, ceiling_t, jnp.where(hit, depth, jnp.inf))
    return depth, jnp.where(to_ceiling, CEILING, jnp.where(hit, face, MISS))


def _render_frame(params, scene, position, yaw):
    n = _range_cells(params, scene_lib.RESOLUTION)
    res = scene.res
    cam_h = jnp.float32(params.camera_height)
    directions, planar = _column_rays(params, yaw)
    cell_xz = (jnp.stack([position[0], position[2]]) - scene.origin) / res
    rays = _Rays(cell_xz, directions)
    before_all, before_x, m = _first_hits(params, scene, rays, planar[:, None], n, cam_h)
    hit = before_all < 2 * n + 1
    h_hit, t_hit, kind_hit, ci_hit, cj_hit = _hit_cells(scene, rays, planar, before_all, before_x, n)
    mm = m[:, None]
    depth, face = _surface(scene, h_hit, t_hit, kind_hit, hit, mm, cam_h)

    material = jnp.where(face == CEILING, scene_lib.CEILING_MATERIAL, _gather(scene.material, ci_hit, cj_hit, scene_lib.FIRST_WALL))
    rgb = _shade(params, position, directions, planar, depth, face, material, mm, cam_h)
    depth_m = jnp.clip(depth, params.min_depth, params.max_depth)  # docs/streamvln_facts.md, "Depth sensor"
    return rgb, depth_m[..., None].astype(jnp.float32)


def _hit_cells(scene, rays, planar, before_all, before_x, n):
    """Height, entry planar depth, entry face and cell of each pixel's hit cell [H, W] from the counts of cells
    before it (a pixel with no hit gets some crossing cell; its attributes are unused)."""
    rays_t = _Transposed(rays)
    before_z = jnp.maximum(before_all - before_x - 1, 0)
    kx = jnp.minimum(before_x, n - 1)
    kz = jnp.minimum(before_z, n - 1)
    sx, bx = _crossing(rays_t, 0, kx.astype(jnp.float32), n)
    sz, bz = _crossing(rays_t, 1, kz.astype(jnp.float32), n)
    is_x = (before_x < n) & (bx.astype(jnp.int32) == before_z)
    at_start = before_all == 0
    cxi, cxj = _entered_cell(rays_t, 0, kx, bx.astype(jnp.int32))
    czi, czj = _entered_cell(rays_t, 1, kz, bz.astype(jnp.int32))
    ci = jnp.where(at_start, rays_t.col("base", 0), jnp.where(is_x, cxi, czi))
    cj = jnp.where(at_start, rays_t.col("base", 1), jnp.where(is_x, cxj, czj))
    s = jnp.where(at_start, 0.0, jnp.where(is_x, sx, sz))
    kind = jnp.where(at_start, TOP, jnp.where(is_x, FACE_X, FACE_Z))
    h = _column_height(scene, ci, cj, s, n)
    return h, s * scene.res * planar[None, :], kind, ci, cj


class _Transposed:
    """A `_Rays` view whose per-column constants are [1, W], to broadcast against [H, W] pixel arrays."""

    def __init__(self, rays):
        self.rays = rays

    def col(self, name, axis):
        return self.rays.col(name, axis).T


def _select(index, values):
    """values[index] for a short constant table, as selects (XLA CPU gathers cost more per pixel)."""
    out = jnp.float32(values[0])
    for i, v in enumerate(values[1:], 1):
        out = jnp.where(index == i, jnp.float32(v), out)
    return out


def _hash(a, b, c=0):
    """Cheap integer hash -> [0, 1) for procedural textures."""
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(jnp.float32) / 65536.0


def _texture(material_kind, wx, wy, wz, face):
    """Brightness multiplier of a procedural texture at world point (wx, wy, wz) (y above the floor). Material
    kinds: 0 tiles, 1 wood planks, 2 carpet, 3 wall, 4 furniture; the hashed kinds pick their cell arguments
    first and hash once per pixel."""
    u = jnp.where(face == FACE_X, wz, wx)
    tile = ((jnp.floor(wx / 0.5) + jnp.floor(wz / 0.5)) % 2) * 0.12 + 0.88
    grout = jnp.where((jnp.abs(wx / 0.5 - jnp.round(wx / 0.5)) < 0.03) | (jnp.abs(wz / 0.5 - jnp.round(wz / 0.5)) < 0.03), 0.7, 1.0)
    pick = lambda *by_kind: _select(material_kind, by_kind)
    on_wall = material_kind >= 3
    a = jnp.floor(jnp.where(on_wall, u, wx) / pick(1.0, 0.18, 0.05, 0.1, 0.2)).astype(jnp.int32)
    b_arg = jnp.where(on_wall, wy, wz) / pick(1.0, 1.2, 0.05, 0.1, 0.2)
    b = jnp.floor(jnp.where(material_kind == 1, b_arg + a * 0.37, b_arg)).astype(jnp.int32)
    hashed = pick(0, 0.8, 0.9, 0.93, 0.9) + pick(0, 0.25, 0.1, 0.07, 0.1) * _hash(a, b, jnp.where(material_kind == 4, 7, 0))
    hashed = jnp.where((material_kind == 3) & (wy < 0.1), 0.55, hashed)  # skirting board
    return jnp.where(material_kind == 0, tile * grout, hashed)


def _shade(params, position, directions, planar, depth, face, material, mm, cam_h):
    finite = jnp.where(jnp.isfinite(depth), depth, params.max_depth)
    dist = finite / planar[None, :]
    wx = position[0] + dist * directions[None, :, 0]
    wz = position[2] + dist * directions[None, :, 1]
    wy = cam_h + mm * finite
    # one gather of (r, g, b, kind) per pixel
    table = jnp.asarray(np.concatenate([scene_lib.MATERIAL_RGB, scene_lib.MATERIAL_KIND[:, None]], 1), jnp.float32)
    looked_up = table[material]
    base, kind = looked_up[..., :3], looked_up[..., 3].astype(jnp.int32)
    tex = _texture(kind, wx, wy, wz, face)
    light = _select(face, SHADE_VALUES) * tex * (1.0 - 0.035 * jnp.minimum(finite, 10.0))
    rgb = base * light[..., None]
    return jnp.clip(rgb, 0, 255).astype(jnp.uint8)
