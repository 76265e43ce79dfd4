"""The fast renderer equals the previous exact-merge renderer (kept here as the reference) pixel for pixel.

Tolerance: bit-identical rgb uint8 and depth float32, except in image columns where the reference's closed-form
merge ranks collide (two grid-line crossings within float rounding of each other, e.g. near a cell corner): there
the reference leaves an empty slot (distance 0) and renders garbage, so those columns are excluded and must be
rare (< 1% of columns)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax.sim import core
from streamvln_jax.sim import render as fast
from streamvln_jax.sim.render import _column_rays, _range_cells, _surface  # shared with the reference
from streamvln_jax.sim import scene as scene_lib
from streamvln_jax.vlnce.camera import intrinsics_values
from streamvln_jax.sim.scene import generate_scene

TOP, FACE_X, FACE_Z, CEILING, MISS = range(5)
SHADE = jnp.array([1.0, 0.82, 0.66, 0.92, 0.0], jnp.float32)

# ---- reference: the previous renderer (scatter merge of crossings, searchsorted per pixel, 5 textures per pixel)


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
    take = lambda a: jnp.take_along_axis(a.T, idx_c, axis=0)
    h_hit, t_hit, kind_hit = take(h), take(t_in), take(kind)
    ci_hit, cj_hit = take(ci), take(cj)
    mm = m[:, None]
    depth, face = _surface(scene, h_hit, t_hit, kind_hit, hit, mm, cam_h)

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


# ---- the comparison


def _collided_columns(params, scene, position, yaw):
    """Columns whose reference merge ranks are not a permutation of 0..2n-1."""
    n = _range_cells(params, scene_lib.RESOLUTION)
    directions, _ = _column_rays(params, jnp.float32(yaw))
    cell_xz = (jnp.stack([position[0], position[2]]) - scene.origin) / scene.res
    k = np.arange(n, dtype=np.float32)
    bad = []
    for w, d in enumerate(np.asarray(directions)):
        d = jnp.asarray(d)
        mag = jnp.maximum(jnp.abs(d), 1e-7)
        base = jnp.floor(cell_xz)
        first = jnp.where(d >= 0, base + 1.0 - cell_xz, cell_xz - base)
        s = (first[:, None] + k[None, :]) / mag[:, None]
        before_x = jnp.clip(jnp.floor(s[0] * mag[1] - first[1]) + 1, 0, n)
        before_z = jnp.clip(jnp.ceil(s[1] * mag[0] - first[0]), 0, n)
        if len(np.unique(np.concatenate([k + before_x, k + before_z]))) != 2 * n:
            bad.append(w)
    return bad


def _random_poses(scene, rng, count):
    free = np.argwhere(np.asarray(scene.obstacle_distance) > 0.2)
    for _ in range(count):
        xz = (free[rng.integers(len(free))] + rng.random(2)) * float(scene.res) + np.asarray(scene.origin)
        yield np.array([xz[0], float(scene.floor_y), xz[1]], np.float32), np.float32(rng.uniform(-math.pi, math.pi))


@pytest.mark.parametrize("seed", [0, 3])
def test_fast_renderer_equals_reference(seed):
    params = core.EnvParams(height=96, width=128)
    scene = core.to_device(generate_scene(seed, size_range=(6.0, 8.0)))
    ref = jax.jit(lambda p, y: render(params, scene, p, y))
    new = jax.jit(lambda p, y: fast.render(params, scene, p, y))
    rng = np.random.default_rng(seed)
    for position, yaw in _random_poses(scene, rng, 4):
        rgb_ref, depth_ref = map(np.asarray, ref(position, yaw))
        rgb_new, depth_new = map(np.asarray, new(position, yaw))
        keep = np.ones(params.width, bool)
        keep[_collided_columns(params, scene, position, yaw)] = False
        assert keep.mean() > 0.99
        np.testing.assert_array_equal(rgb_new[:, keep], rgb_ref[:, keep])
        np.testing.assert_array_equal(depth_new[:, keep], depth_ref[:, keep])


def test_batched_render_equals_per_frame():
    """vmapped over frames (run frame by frame on CPU) and over a batch of scenes equals single jitted renders."""
    params = core.EnvParams(height=24, width=32)
    scenes = [generate_scene(s, size_range=(6.0, 8.0), pad_to=192) for s in (0, 3)]
    stacked = core.to_device(scene_lib.stack_scenes(scenes))
    rng = np.random.default_rng(1)
    poses = [next(_random_poses(s, rng, 1)) for s in scenes]
    positions, yaws = np.stack([p for p, _ in poses]), np.stack([y for _, y in poses])
    batched = jax.jit(jax.vmap(lambda s, p, y: fast.render(params, s, p, y)))(stacked, positions, yaws)
    one = jax.jit(lambda s, p, y: fast.render(params, s, p, y))
    for b, s in enumerate(scenes):
        single = one(core.to_device(s), positions[b], yaws[b])
        for got, want in zip(batched, single):
            np.testing.assert_array_equal(np.asarray(got[b]), np.asarray(want))
