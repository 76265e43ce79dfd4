"""JAX metrics on padded, vmapped inputs equal the NumPy metrics (docs/streamvln_facts.md, "Metrics")."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax.vlnce.metrics import METRIC_KEYS, episode_metrics
from streamvln_jax.eval.metrics_jax import dtw_distance_masked, episode_metrics_jax

T_PAD, R_PAD = 40, 24


def random_episode(rng):
    """A padded trajectory with turns in place (repeats), random stop, random gt length (0 = no gt)."""
    steps = int(rng.integers(1, T_PAD))
    moves = rng.random(steps) < 0.6
    heading = np.cumsum(rng.choice([-1, 1], size=steps) * np.pi / 12 * ~moves)
    delta = 0.25 * np.stack([np.sin(heading), np.zeros(steps), -np.cos(heading)], 1) * moves[:, None]
    positions = np.concatenate([np.zeros((1, 3)), np.cumsum(delta, 0)]).astype(np.float32)
    goal = rng.normal(0.0, 2.0, size=3).astype(np.float32)
    geodesic = np.linalg.norm(positions - goal, axis=1) * float(rng.uniform(1.0, 1.3))
    num_gt = int(rng.integers(0, R_PAD + 1))
    gt = (np.cumsum(rng.normal(0, 0.25, size=(max(num_gt, 1), 3)), 0)).astype(np.float32)[:num_gt]
    return positions, geodesic.astype(np.float32), bool(rng.random() < 0.7), gt


def pad(positions, geodesic, gt):
    n = len(positions)
    padded_pos = np.zeros((T_PAD + 1, 3), np.float32)
    padded_pos[:n] = positions
    padded_pos[n:] = 123.0  # garbage beyond the valid prefix must not matter
    padded_geo = np.full(T_PAD + 1, -7.0, np.float32)
    padded_geo[:n] = geodesic
    valid = np.arange(T_PAD + 1) < n
    padded_gt = np.full((R_PAD, 3), 55.0, np.float32)
    padded_gt[: len(gt)] = gt
    return padded_pos, padded_geo, valid, padded_gt, np.arange(R_PAD) < len(gt)


def test_jax_metrics_equal_numpy_on_random_padded_batch():
    rng = np.random.default_rng(1)
    cases = [random_episode(rng) for _ in range(24)]
    cases[0] = (cases[0][0], np.full_like(cases[0][1], 2.99), True, cases[0][3])  # success boundary
    cases[1] = (cases[1][0], np.full_like(cases[1][1], 3.0), True, cases[1][3])
    padded = [pad(p, g, gt) for p, g, _, gt in cases]
    batch = [np.stack(parts) for parts in zip(*padded)]
    stopped = np.array([c[2] for c in cases])
    pos, geo, valid, gt, gt_mask = batch
    batched = jax.jit(jax.vmap(episode_metrics_jax))(pos, geo, valid, stopped, gt, gt_mask)
    for i, (positions, geodesic, stop, gt_locations) in enumerate(cases):
        expected = episode_metrics(positions, geodesic, stop, gt_locations if len(gt_locations) else None)
        for key in METRIC_KEYS:
            got = float(batched[key][i])
            if math.isnan(expected[key]):
                assert math.isnan(got), (i, key)
            else:
                # recorded tolerance: float32 in JAX against float64 in NumPy
                assert got == pytest.approx(expected[key], rel=2e-5, abs=2e-5), (i, key)
    assert batched["steps"].dtype == jnp.int32


def test_masked_dtw_skips_rows_exactly():
    rng = np.random.default_rng(2)
    query = rng.normal(size=(12, 3)).astype(np.float32)
    keep = rng.random(12) < 0.5
    keep[0] = True
    reference = rng.normal(size=(7, 3)).astype(np.float32)
    got = float(dtw_distance_masked(jnp.asarray(query), jnp.asarray(keep), jnp.asarray(reference), jnp.ones(7, bool)))
    from streamvln_jax.vlnce.metrics import dtw_distance

    assert got == pytest.approx(dtw_distance(query[keep], reference), rel=1e-5)


def test_no_recompile_across_batches():
    fn = jax.jit(jax.vmap(episode_metrics_jax))
    rng = np.random.default_rng(3)
    for _ in range(2):
        cases = [random_episode(rng) for _ in range(4)]
        pos, geo, valid, gt, gt_mask = [np.stack(x) for x in zip(*[pad(p, g, r) for p, g, _, r in cases])]
        fn(pos, geo, valid, np.array([c[2] for c in cases]), gt, gt_mask)
    assert fn._cache_size() == 1
