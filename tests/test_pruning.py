"""Voxel pruning: Algorithm 1 against a plain Python version, and the back-projection geometry."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from streamvln_jax.agent import token_voxel_ids, voxel_prune_mask
from streamvln_jax.sim import camera_to_world
from streamvln_jax.vlnce.camera import intrinsics_values

GEOMETRY_TOL = 1e-4  # metres, float32 back-projection of points within ~10 m


def algorithm1(voxels: np.ndarray, stride: int, threshold: float) -> np.ndarray:
    """docs/streamvln_facts.md, "Voxel pruning", Algorithm 1, line by line."""
    t_len, h, w = voxels.shape
    mask = np.zeros(voxels.shape, bool)
    latest = {}
    for t in range(t_len):
        for x in range(h):
            for y in range(w):
                v = int(voxels[t, x, y])
                if v < 0:
                    continue
                key = (t // stride, v)
                if key not in latest or t > latest[key][0]:
                    latest[key] = (t, x, y)
    for t, x, y in latest.values():
        mask[t, x, y] = True
    for t in range(t_len):
        if mask[t].sum() < threshold * h * w:
            mask[t] = False
    return mask


_mask = jax.jit(voxel_prune_mask)  # stride and threshold traced: one compile per shape


@st.composite
def voxel_maps(draw):
    t = draw(st.sampled_from([1, 5, 9]))  # few shapes keep compiles few
    h, w = draw(st.sampled_from([(1, 1), (2, 3), (4, 4)]))
    vocab = draw(st.integers(1, 12))  # few distinct voxels -> many duplicates
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    ids = rng.integers(-3, vocab, (t, h, w)).astype(np.int32)
    if draw(st.booleans()):
        ids[rng.integers(0, t)] = -1  # an all-invalid frame
    if draw(st.booleans()):
        ids = np.where(ids >= 0, ids + (1 << 29), ids)  # large ids hash like real ones
    stride = draw(st.sampled_from([1, 2, 3, 8, 100]))  # 100: a single group
    threshold = draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 1.0]))
    return ids, stride, threshold


@settings(max_examples=250, deadline=None)
@given(voxel_maps())
def test_prune_mask_equals_plain_algorithm1(case):
    ids, stride, threshold = case
    got = np.asarray(_mask(jnp.asarray(ids), jnp.int32(stride), jnp.float32(threshold)))
    np.testing.assert_array_equal(got, algorithm1(ids, stride, threshold))


def test_prune_mask_edge_cases_and_vmap():
    rng = np.random.default_rng(0)
    ids = rng.integers(-1, 5, (6, 3, 3)).astype(np.int32)
    # All invalid: nothing kept. Stride 1 and threshold 0: every frame keeps one token per distinct voxel.
    assert not np.asarray(voxel_prune_mask(jnp.full((4, 2, 2), -1), 2, 0.0)).any()
    frame_unique = np.asarray(voxel_prune_mask(jnp.asarray(ids), 1, 0.0)).reshape(6, -1).sum(1)
    assert frame_unique.tolist() == [len(set(f[f >= 0].tolist())) for f in ids.reshape(6, -1)]
    # Threshold 1 keeps only frames all of whose tokens survive.
    full = np.asarray(voxel_prune_mask(jnp.asarray(ids), 3, 1.0))
    assert all(f.all() or not f.any() for f in full)
    batch = rng.integers(-2, 6, (5, 7, 2, 3)).astype(np.int32)
    got = np.asarray(jax.jit(jax.vmap(lambda v: voxel_prune_mask(v, 2, 0.25)))(jnp.asarray(batch)))
    for b in range(5):
        np.testing.assert_array_equal(got[b], algorithm1(batch[b], 2, 0.25))


# ---------------------------------------------------------------------------------------------- geometry

H = W = 384
# StreamVLN's squashed intrinsics (docs/streamvln_facts.md, "Camera, pose and intrinsics")
FX, FY, CX, CY = intrinsics_values(H, W, 79.0)
K = np.array([[FX, 0, CX, 0], [0, FY, CY, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)


def plain_back_project(u, v, d, k, pose):
    cam = np.array([(u - k[0, 2]) / k[0, 0] * d, (v - k[1, 2]) / k[1, 1] * d, d, 1.0])
    return (np.asarray(pose, np.float64) @ cam)[:3]


def wall_depth(pose, wall_z, h=H, w=W):
    """Planar z-depth image of the world plane z = wall_z seen from a camera-to-world pose (plain per pixel)."""
    pose = np.asarray(pose, np.float64)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - CX) / FX, (vv - CY) / FY, np.ones_like(uu)], -1)  # camera point at z-depth 1
    world_dir = rays @ pose[:3, :3].T
    depth = (wall_z - pose[2, 3]) / world_dir[..., 2]
    return np.where(depth > 0, depth, 0.0).astype(np.float32)


def test_back_projection_of_a_known_point_returns_it():
    pose = np.asarray(camera_to_world(jnp.array([1.3, 0.1, -2.2]), 0.7, 1.25))
    point = np.array([1.3 - 3.1 * math.sin(0.7) + 0.4, 1.9, -2.2 - 3.1 * math.cos(0.7)])
    cam = np.linalg.inv(pose.astype(np.float64)) @ np.append(point, 1.0)
    # Put the point at the centre of token (5, 9) of a 14x14 grid; depth is its z in camera coordinates.
    u_c, v_c = (9 + 0.5) * W / 14 - 0.5, (5 + 0.5) * H / 14 - 0.5
    k = K.astype(np.float64).copy()
    k[0, 2] = u_c - k[0, 0] * cam[0] / cam[2]
    k[1, 2] = v_c - k[1, 1] * cam[1] / cam[2]
    depth = np.full((1, H, W), cam[2], np.float32)
    for voxel in (0.05, 0.2):
        ids = np.asarray(token_voxel_ids(jnp.asarray(depth), jnp.asarray(k[None], jnp.float32),
                                         jnp.asarray(pose[None]), voxel))
        cells = np.floor(point / voxel).astype(np.int64) + 512
        assert ids[0, 5, 9] == (cells[0] << 20) | (cells[1] << 10) | cells[2]
    assert np.allclose(plain_back_project(u_c, v_c, cam[2], k, pose), point, atol=GEOMETRY_TOL)


def test_planar_wall_from_two_poses_lands_in_the_same_voxels():
    # Two cameras (different positions and yaws) facing the plane z = -4 of the world.
    poses = [np.asarray(camera_to_world(jnp.array(p), yaw, 1.25)) for p, yaw in (([0.0, 0.0, 0.0], 0.0),
                                                                                   ([0.6, 0.0, -0.5], 0.15))]
    depth = np.stack([wall_depth(p, -4.0) for p in poses])
    ids = np.asarray(token_voxel_ids(jnp.asarray(depth), jnp.asarray(np.stack([K, K])), jnp.asarray(np.stack(poses)),
                                     0.4))
    assert (ids >= 0).all()
    # Every token's voxel is on the wall's voxel slab, and the two views share many voxels.
    z_cell = (ids & 1023) - 512
    assert set(np.unique(z_cell).tolist()) <= {math.floor(-4.0 / 0.4), math.floor(-4.0 / 0.4) - 1}
    shared = np.intersect1d(ids[0], ids[1]).size
    assert shared >= 0.3 * np.unique(ids[0]).size
    # Each token's voxel equals that of its own world point computed pixel by pixel in float64.
    for t in range(2):
        for i, j in ((0, 0), (7, 3), (13, 13)):
            u, v = (j + 0.5) * W / 14 - 0.5, (i + 0.5) * H / 14 - 0.5
            d = depth[t, int((i + 0.5) * H / 14), int((j + 0.5) * W / 14)]
            p = plain_back_project(u, v, d, K, poses[t])
            c = np.floor(p / 0.4).astype(np.int64) + 512
            assert ids[t, i, j] == (c[0] << 20) | (c[1] << 10) | c[2]


@pytest.mark.parametrize("reduce", ["center", "median", "mean"])
def test_invalid_depth_gives_negative_ids(reduce):
    pose = np.eye(4, dtype=np.float32)[None]
    depth = np.full((1, 28, 28), 2.0, np.float32)
    depth[0, 0:2, 0:2] = 0.0  # token (0, 0): zero
    depth[0, 2:4, 2:4] = np.nan  # token (1, 1): NaN
    depth[0, 4:6, 4:6] = 12.0  # token (2, 2): beyond max depth
    k = np.array([[20, 0, 13.5, 0], [0, 20, 13.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)[None]
    ids = np.asarray(token_voxel_ids(jnp.asarray(depth), jnp.asarray(k), jnp.asarray(pose), 0.1, grid=(14, 14),
                                     reduce=reduce, max_depth=10.0))
    assert ids[0, 0, 0] < 0 and ids[0, 1, 1] < 0 and ids[0, 2, 2] < 0
    assert (np.delete(ids[0].reshape(-1), [0, 15, 30]) >= 0).all()
    # Out of the packed range (more than 2^9 cells from the origin) is invalid, not a collision.
    far = np.asarray(token_voxel_ids(jnp.asarray(depth), jnp.asarray(k), jnp.asarray(pose), 0.001, grid=(14, 14),
                                     reduce=reduce))
    assert (far[0] < 0).all()


def test_both_clip_values_of_the_depth_range_are_invalid():
    """A sensor clipped to [0.5, 5] m (the RxR-Habitat challenge's) reads 0.5 for anything nearer: no surface."""
    pose = np.eye(4, dtype=np.float32)[None]
    depth = np.full((1, 14, 14), 2.0, np.float32)
    depth[0, 0, 0], depth[0, 1, 1] = 0.5, 5.0
    k = np.array([[7, 0, 6.5, 0], [0, 7, 6.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)[None]
    ids = np.asarray(token_voxel_ids(jnp.asarray(depth), jnp.asarray(k), jnp.asarray(pose), 0.1, grid=(14, 14),
                                     max_depth=5.0, min_depth=0.5))
    assert ids[0, 0, 0] < 0 and ids[0, 1, 1] < 0
    assert (np.delete(ids[0].reshape(-1), [0, 15]) >= 0).all()


def test_median_and_mean_reduce_over_valid_pixels():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 3.0, (2, 30, 30)).astype(np.float32)  # 30/7: uneven cells of 4 or 5 pixels
    depth[0, :5, :5] = 0.0
    depth[0, 0, 0] = 1.5
    k = np.tile(np.array([[25, 0, 14.5, 0], [0, 25, 14.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32), (2, 1, 1))
    pose = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    edges = np.floor(np.arange(8) * 30 / 7).astype(int)
    for reduce, fn in (("median", np.median), ("mean", np.mean)):
        ids = np.asarray(token_voxel_ids(jnp.asarray(depth), jnp.asarray(k), jnp.asarray(pose), 0.01, grid=(7, 7),
                                         reduce=reduce))
        for t, i, j in ((0, 0, 0), (1, 3, 4), (0, 6, 6)):
            cell = depth[t, edges[i]:edges[i + 1], edges[j]:edges[j + 1]]
            d = fn(cell[cell > 0])
            u, v = (j + 0.5) * 30 / 7 - 0.5, (i + 0.5) * 30 / 7 - 0.5
            c = np.floor(plain_back_project(u, v, d, k[0], pose[0]) / 0.01).astype(np.int64) + 512
            # A float32 reduction may land on the other side of a cell boundary only when p is within 1e-5 of it.
            assert ids[t, i, j] == (c[0] << 20) | (c[1] << 10) | c[2]
