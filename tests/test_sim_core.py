"""GridWorld-CE: renderer vs a brute-force ray cast, motion/sliding vs NumPy references, conventions, geodesics."""

import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax.sim import core, geometry
from streamvln_jax.sim.geodesic import UNREACHABLE, distance_field
from streamvln_jax.sim.scene import RESOLUTION, cell_to_world, generate_scene, load_scene, save_scene, stack_scenes
from streamvln_jax.vlnce.camera import intrinsics_values

SMALL = core.EnvParams(height=48, width=64, squash_from=(480, 640), render=True)


@pytest.fixture(scope="module")
def scene():
    return generate_scene(3, size_range=(6.0, 8.0), pad_to=192)


RENDER = jax.jit(core.render, static_argnums=0)


def _pose(scene, k):
    """A free position and the yaw (of 24) with the longest free view, so the floor shows."""
    cells = np.argwhere(np.asarray(scene.obstacle_distance) > 0.4)
    xz = cell_to_world(scene, cells[(k * 7919) % len(cells)])
    height = np.asarray(scene.height)

    def free_run(yaw):
        for r in np.arange(0.05, 8, 0.05):
            ij = np.floor((xz + r * np.array([-math.sin(yaw), -math.cos(yaw)]) - scene.origin) / RESOLUTION).astype(int)
            if height[ij[0], ij[1]] > 0:
                return r
        return 8.0

    yaw = max((math.radians(15 * i) for i in range(24)), key=free_run) - 0.3
    return np.array([xz[0], float(scene.floor_y), xz[1]], np.float32), yaw


def _brute_depth(params, scene, position, yaw, step=0.002):
    """Marches each pixel's 3-D ray in 2 mm steps; the first sample inside a column or above the ceiling is the
    hit; returns planar depth (m), clipped to max_depth."""
    fx, fy, cx, cy = intrinsics_values(params.height, params.width, params.hfov, params.squash_from)
    height, res, origin = np.asarray(scene.height), float(scene.res), np.asarray(scene.origin)
    fwd = np.array([-math.sin(yaw), -math.cos(yaw)])
    right = np.array([math.cos(yaw), -math.sin(yaw)])
    t = np.arange(step, params.max_depth + step, step)  # planar depth samples
    out = np.full((params.height, params.width), params.max_depth, np.float32)
    for u in range(params.width):
        a = (u - cx) / fx
        xz = np.array([position[0], position[2]]) + t[:, None] * (fwd + a * right)[None, :]
        ij = np.floor((xz - origin) / res).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < height.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < height.shape[1])
        col = np.where(inside, height[np.clip(ij[:, 0], 0, height.shape[0] - 1), np.clip(ij[:, 1], 0, height.shape[1] - 1)], scene.ceiling)
        for v in range(params.height):
            y = params.camera_height - (v - cy) / fy * t
            hit = (y < col) | (y > float(scene.ceiling))
            k = np.argmax(hit)
            if hit[k]:
                out[v, u] = t[k]
    return out


def test_depth_matches_brute_force_ray_cast(scene):
    render = lambda s, p, y: RENDER(SMALL, s, p, y)  # noqa: E731
    dev = core.to_device(scene)
    for k in range(3):
        position, yaw = _pose(scene, k)
        _, depth = render(dev, position, yaw)
        ref = _brute_depth(SMALL, scene, position, yaw)
        err = np.abs(np.asarray(depth)[..., 0] - ref)
        # tolerance: the 2 mm march step (plus float32); a few pixels may graze a box edge differently
        assert np.mean(err < 0.01) > 0.99, np.sort(err.ravel())[-10:]
        assert np.median(err) < 0.003


def test_depth_obs_normalised_and_rgb_uint8(scene):
    state, obs = jax.jit(core.reset, static_argnums=0)(SMALL, core.to_device(scene), _episode(scene))
    assert obs["rgb"].dtype == jnp.uint8 and obs["rgb"].shape == (48, 64, 3)
    assert obs["depth"].shape == (48, 64, 1) and float(obs["depth"].min()) >= 0 and float(obs["depth"].max()) <= 1
    assert len(np.unique(np.asarray(obs["rgb"]).reshape(-1, 3), axis=0)) > 20  # textured, not flat


def test_backprojected_pixels_lie_on_surfaces(scene):
    """intrinsics_matrix + camera_to_world back-project every depth pixel onto a surface of the heightfield: the
    floor (y = floor_y), the ceiling, or within 5 mm of an occupied column at most as tall as the column."""
    params = SMALL
    height = np.asarray(scene.height)
    for k in range(3):
        position, yaw = _pose(scene, k)
        _, depth = RENDER(params, core.to_device(scene), position, yaw)
        K = geometry.intrinsics_matrix(params)
        T = np.asarray(geometry.camera_to_world(position, yaw, params.camera_height))
        v, u = np.mgrid[0 : params.height, 0 : params.width]
        z = np.asarray(depth)[..., 0]
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)], -1)
        world = cam @ T.T
        y = world[..., 1] - float(scene.floor_y)
        near_h = np.zeros_like(y)
        for dx in (-0.005, 0.0, 0.005):
            for dz in (-0.005, 0.0, 0.005):
                ij = np.floor((world[..., [0, 2]] + [dx, dz] - np.asarray(scene.origin)) / RESOLUTION).astype(int)
                near_h = np.maximum(near_h, height[np.clip(ij[..., 0], 0, 191), np.clip(ij[..., 1], 0, 191)])
        on_floor = np.abs(y) < 5e-3
        on_ceiling = np.abs(y - float(scene.ceiling)) < 5e-3
        on_column = (near_h > 0) & (y <= near_h + 5e-3)
        valid = z < params.max_depth - 1e-3
        assert valid.mean() > 0.9 and on_floor[valid].mean() > 0.03
        assert np.all((on_floor | on_ceiling | on_column)[valid])


def test_default_intrinsics_are_streamvln_squashed():
    K = geometry.intrinsics_matrix(core.EnvParams())
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], [232.915, 310.553, 191.7, 191.6], atol=1e-3)


# ---------------------------------------------------------------------------------------------------- motion


def _wall_scene(wall_i=60):
    """Open 6 x 6 m room with a wall filling cells i >= wall_i."""
    n = 120
    height = np.zeros((n, n), np.float32)
    height[:2], height[-2:], height[:, :2], height[:, -2:] = 3.0, 3.0, 3.0, 3.0
    height[wall_i:] = 3.0
    from streamvln_jax.sim.scene import _assemble

    rng = np.random.default_rng(0)
    s = _assemble(rng, height, np.zeros((n, n), np.int32), np.zeros((n, n), np.int32), np.full((n, n), -1, np.int32),
                  [], [], 3.0, 0.0, np.array([0.0, 0.0], np.float32), n)
    return s


def _slide_reference(start, yaw, step, boundary_x, sliding):
    """Continuous reference: the navigable region is x < boundary_x. With sliding, Detour's moveAlongSurface
    clamps the normal coordinate and keeps the whole tangential move; without, the agent stops on the wall."""
    d = step * np.array([-math.sin(yaw), -math.cos(yaw)])
    end = np.asarray(start) + d
    if end[0] < boundary_x:
        return end
    if sliding:
        return np.array([boundary_x, end[1]])
    frac = (boundary_x - start[0]) / d[0]
    return np.asarray(start) + frac * d


def _substep_reference(nav, origin, res, start, end, substeps, sliding):
    """Plain-loop NumPy twin of core.try_step."""
    ok = lambda p: nav[int(math.floor((p[0] - origin[0]) / res)), int(math.floor((p[1] - origin[1]) / res))]  # noqa
    p, d, blocked = np.asarray(start, np.float64), (np.asarray(end) - np.asarray(start)) / substeps, False
    for _ in range(substeps):
        full, ox, oz = p + d, p + [d[0], 0], p + [0, d[1]]
        if sliding:
            if ok(full):
                p = full
            elif ok(ox) and (abs(d[0]) >= abs(d[1]) or not ok(oz)):
                p = ox
            elif ok(oz):
                p = oz
        else:
            blocked = blocked or not ok(full)
            if not blocked:
                p = full
    return p


@pytest.mark.parametrize("sliding", [True, False])
def test_motion_and_sliding_against_references(sliding):
    scene = _wall_scene()
    params = core.EnvParams(render=False, allow_sliding=sliding)
    nav = np.asarray(scene.navigable)
    boundary_x = np.max(np.argwhere(nav)[:, 0] + 1) * RESOLUTION  # right edge of the last navigable column
    dev = core.to_device(scene)
    rng = np.random.default_rng(1)
    step = jax.jit(lambda st, a, e: core.step(params, dev, e, st, a))
    checked = 0
    for angle in [-80, -60, -45, -30, -10, 10, 30, 45, 60, 80]:  # heading relative to the wall normal (+x)
        yaw = math.radians(-90 - angle)  # forward = +x rotated by `angle` toward -z/+z
        for gap in [0.02, 0.08, 0.15, 0.3]:
            start = np.array([boundary_x - gap - 1e-3, 2.0 + rng.uniform(0, 1)])
            ep = _episode_at(scene, start, yaw)
            state, _ = core.reset(params, dev, ep)
            state, _, info = step(state, 1, ep)
            got = np.asarray(info["position"])[[0, 2]]
            twin = _substep_reference(nav, scene.origin, RESOLUTION, start, start + 0.25 * np.array([-math.sin(yaw), -math.cos(yaw)]), params.substeps, sliding)
            np.testing.assert_allclose(got, twin, atol=1e-5)
            ref = _slide_reference(start, yaw, 0.25, boundary_x, sliding)
            # within one sub-move (2.5 cm) of the continuous answer
            assert np.linalg.norm(got - ref) <= 0.25 / params.substeps + 1e-4, (angle, gap, got, ref)
            requested = 0.25**2
            expect_collided = np.sum((ref - start) ** 2) + 1e-5 < requested
            if abs(np.sum((ref - start) ** 2) - requested) > 0.01:  # clear cases only
                assert bool(info["collided"]) == expect_collided, (angle, gap)
                checked += 1
    assert checked >= 15


def test_turns_are_exact_and_never_collide():
    scene = _wall_scene()
    params = core.EnvParams(render=False)
    dev = core.to_device(scene)
    ep = _episode_at(scene, np.array([1.5, 3.0]), 0.3)
    state, _ = core.reset(params, dev, ep)
    step = jax.jit(lambda st, a: core.step(params, dev, ep, st, a))
    for k in range(1, 25):
        state, obs, info = step(state, 2)
        assert not bool(info["collided"])
        expected = (0.3 + k * math.radians(15) + math.pi) % (2 * math.pi) - math.pi
        assert abs(float(state.yaw) - expected) < 1e-6 or abs(abs(float(state.yaw) - expected) - 2 * math.pi) < 1e-6
    assert abs(float(state.yaw) - 0.3) < 1e-6  # 24 x 15 = 360 degrees, no drift
    np.testing.assert_allclose(np.asarray(state.position), ep.start_position, atol=0)


def test_done_state_is_a_noop_and_step_limit():
    scene = _wall_scene()
    params = core.EnvParams(render=False, max_steps=3)
    dev = core.to_device(scene)
    ep = _episode_at(scene, np.array([1.5, 3.0]), 0.0)
    state, _ = core.reset(params, dev, ep)
    state, _, _ = core.step(params, dev, ep, state, 0)
    assert bool(state.stopped) and bool(state.done)
    again, _, _ = core.step(params, dev, ep, state, 1)
    for a, b in zip(again, state):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state, _ = core.reset(params, dev, ep)
    for _ in range(3):
        state, _, info = core.step(params, dev, ep, state, 2)
    assert bool(info["done"]) and not bool(info["stopped"]) and int(state.steps) == 3


# ---------------------------------------------------------------------------------------------------- signs


def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _qrot(q, v):
    qv = np.r_[v, 0.0]
    conj = np.array([-q[0], -q[1], -q[2], q[3]])
    return _qmul(_qmul(q, qv), conj)[:3]


def test_quaternion_gps_compass_signs_hand_computed():
    # identity faces -z; a +90 degree yaw (left turn) faces -x
    np.testing.assert_allclose(_qrot(np.asarray(geometry.yaw_to_quaternion(0.0)), [0, 0, -1]), [0, 0, -1], atol=1e-6)
    q90 = np.asarray(geometry.yaw_to_quaternion(math.pi / 2))
    np.testing.assert_allclose(q90, [0, math.sin(math.pi / 4), 0, math.cos(math.pi / 4)], atol=1e-6)
    np.testing.assert_allclose(_qrot(q90, [0, 0, -1]), [-1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(geometry.forward_xz(math.pi / 2)), [-1, 0], atol=1e-6)
    # start facing -z at the origin: 1 m forward is gps (1, 0); 1 m to the right (+x) is gps (0, 1)
    np.testing.assert_allclose(np.asarray(geometry.gps([0, 0, -1], [0, 0, 0], 0.0)), [1, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(geometry.gps([1, 0, 0], [0, 0, 0], 0.0)), [0, 1], atol=1e-6)
    # start facing -x (yaw +90): moving to -x is forward, to -z is right
    np.testing.assert_allclose(np.asarray(geometry.gps([-2, 0, 0], [0, 0, 0], math.pi / 2)), [2, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(geometry.gps([0, 0, -1], [0, 0, 0], math.pi / 2)), [0, 1], atol=1e-6)
    # compass: Habitat's atan2(h_x, -h_z) of q_agent^-1 q_start applied to -z, hand-computed with quaternions
    for start, yaw in [(0.0, 0.5), (1.0, -0.7), (3.0, -3.0), (-2.0, 2.5)]:
        qa, qs = np.asarray(geometry.yaw_to_quaternion(yaw)), np.asarray(geometry.yaw_to_quaternion(start))
        qa_inv = np.array([-qa[0], -qa[1], -qa[2], qa[3]])
        h = _qrot(_qmul(qa_inv, qs), [0, 0, -1])
        expected = math.atan2(h[0], -h[2])
        got = float(geometry.compass(yaw, start)[0])
        assert abs(math.remainder(got - expected, 2 * math.pi)) < 1e-5  # compass = phi(q_a^-1 q_s) = yaw - start
    assert float(geometry.compass(0.2, 0.0)[0]) > 0  # a left turn is positive
    assert abs(geometry.quaternion_to_yaw([0, -0.9677, 0, 0.2523]) - geometry.quaternion_to_yaw([0, 0.9677, 0, -0.2523])) < 1e-9


# ---------------------------------------------------------------------------------------------------- geodesics


def _dijkstra8(nav, src, res):
    dist = np.full(nav.shape, np.inf)
    dist[src] = 0.0
    heap = [(0.0, src)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if not (di or dj) or not nav[a, b]:
                    continue
                if di and dj and not (nav[i + di, j] and nav[i, j + dj]):
                    continue
                nd = d + math.hypot(di, dj) * res
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    heapq.heappush(heap, (nd, (a, b)))
    return dist


def test_geodesic_between_euclidean_and_8_neighbour_dijkstra():
    for seed in (0, 1):
        scene = generate_scene(seed, size_range=(5.0, 6.0), pad_to=128)
        nav = np.asarray(scene.navigable)
        cells = np.argwhere(nav)
        src = tuple(cells[len(cells) // 3])
        field = distance_field(nav, scene.origin, scene.res, cell_to_world(scene, src))
        ref8 = _dijkstra8(nav, src, float(scene.res))
        reach = np.isfinite(ref8)
        np.testing.assert_array_equal(reach, field < UNREACHABLE / 2)
        euclid = np.linalg.norm(cell_to_world(scene, np.argwhere(reach)) - cell_to_world(scene, src), axis=1)
        ours = field[reach]
        assert np.all(ours >= euclid - 1e-4)
        assert np.all(ours <= ref8[reach] + 1e-4)
        far = ref8[reach] > 3
        ratio = ours[far] / ref8[reach][far]
        assert ratio.mean() < 0.99  # 16 neighbours cut the 8-neighbour bias


def test_a_goal_on_another_island_is_infinitely_far_and_counted_unreachable():
    """A goal off the agent's island (its distance field is the sentinel everywhere the agent can be) is at an
    infinite geodesic, as habitat's: the episode scores 0, its NE stays out of the mean and the summary counts it."""
    from streamvln_jax.eval.metrics_jax import episode_metrics_jax
    from streamvln_jax.vlnce.metrics import json_metrics, summarize

    scene = generate_scene(0, size_range=(5.0, 6.0), pad_to=128)
    start = cell_to_world(scene, np.argwhere(np.asarray(scene.navigable))[0])
    position = jnp.array([start[0], float(scene.floor_y), start[1]], jnp.float32)
    field = distance_field(np.asarray(scene.navigable), scene.origin, scene.res, start)
    # distance_to_goal reads only the episode's goal field: here a goal at the start, then one on another island
    reachable = core.EpisodeArrays(*([None] * len(core.EpisodeArrays._fields)))._replace(distance_field=field)
    island = reachable._replace(distance_field=np.full_like(field, UNREACHABLE))
    assert float(core.distance_to_goal(scene, reachable, position)) < 0.1
    assert math.isinf(float(core.distance_to_goal(scene, island, position)))

    positions = jnp.stack([position, position])
    rows = []
    for episode in (reachable, island):
        geo = jnp.stack([core.distance_to_goal(scene, episode, p) for p in positions])
        m = episode_metrics_jax(positions, geo, jnp.ones(2, bool), True, jnp.zeros((1, 3)), jnp.zeros(1, bool))
        rows.append(json_metrics({k: float(v) for k, v in m.items()}))
    assert rows[1]["distance_to_goal"] is None and (rows[1]["success"], rows[1]["spl"]) == (0.0, 0.0)
    summary = summarize(rows)
    assert summary["unreachable_episodes"] == 1 and summary["distance_to_goal"] == rows[0]["distance_to_goal"]


# ---------------------------------------------------------------------------------------------------- scenes


def test_scene_roundtrip_and_stack(tmp_path, scene):
    path = tmp_path / "s" / "s.npz"
    save_scene(path, scene)
    back = load_scene(path)
    for a, b in zip(scene, back):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = generate_scene(9, size_range=(5.0, 6.0), pad_to=128)
    stacked = stack_scenes([scene, other])
    assert stacked.height.shape == (2, 192, 192)
    np.testing.assert_array_equal(stacked.navigable[1, :128, :128], np.asarray(other.navigable))
    assert not stacked.navigable[1, 128:].any()


def test_load_scene_errors_name_the_file_and_field(tmp_path):
    from streamvln_jax.errors import UserError

    with pytest.raises(UserError, match="not found"):
        load_scene(tmp_path / "missing.npz")
    np.savez(tmp_path / "bad.npz", height=np.zeros((3, 3)))
    with pytest.raises(UserError, match="bad.npz.*material"):
        load_scene(tmp_path / "bad.npz")


# ---------------------------------------------------------------------------------------------------- helpers


class _Ep:
    def __init__(self, start, yaw, goal, y=0.0):
        self.start_position = [float(start[0]), y, float(start[1])]
        self.start_rotation = [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]
        self.goal_position = [float(goal[0]), y, float(goal[1])]
        self.reference_path = [self.start_position, self.goal_position]
        self.gt_locations = None


def _episode_at(scene, start_xz, yaw):
    ep = _Ep(start_xz, yaw, start_xz, float(scene.floor_y))
    arrays = core.to_device(core.episode_arrays(scene, ep))
    return arrays._replace(start_position=np.asarray(ep.start_position, np.float32))


def _episode(scene):
    position, yaw = _pose(scene, 0)
    return _episode_at(scene, position[[0, 2]], yaw)
