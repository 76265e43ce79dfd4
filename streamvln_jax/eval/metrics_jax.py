"""VLN-CE metrics in JAX on padded arrays, for jitted batched rollouts (twin of `metrics.py`).

Static shapes throughout: trajectories are padded to T+1 rows with a `valid` mask, gt locations to R rows with
`gt_mask`. Everything vmaps over episodes. The DTW row update is public so a rollout can also carry the row in its
state and update it once per step (docs/streamvln_facts.md, "GridWorld-CE design": "the DTW row buffer").
"""

from __future__ import annotations

from typing import Dict

import jax
import jax.numpy as jnp

from streamvln_jax.vlnce.metrics import NDTW_DISTANCE, ORACLE_SUCCESS_DISTANCE


def _min_plus_combine(left, right):
    """Composes x -> min(a, c + x) maps: `left` applied first, then `right`.

    right(left(x)) = min(a_r, c_r + min(a_l, c_l + x)) = min(min(a_r, c_r + a_l), (c_l + c_r) + x).
    No subtraction, so the scan is as exact as the sequential recurrence.
    """
    c_left, a_left = left
    c_right, a_right = right
    return c_left + c_right, jnp.minimum(a_right, c_right + a_left)


def dtw_row_init(num_reference: int, dtype=jnp.float32) -> jnp.ndarray:
    """Row 0 of the 1-indexed DTW table, [R+1]: D[0,0] = 0, D[0,j>0] = inf."""
    return jnp.full((num_reference + 1,), jnp.inf, dtype).at[0].set(0.0)


def dtw_row_update(row, point, gt_locations, gt_mask, keep):
    """Next DTW row for query point `point` [3]; returns `row` unchanged where `keep` is False (deduplication).

    D[i,j] = c_j + min(D[i-1,j], D[i-1,j-1], D[i,j-1]); the in-row dependency x_j = min(a_j, c_j + x_{j-1})
    is an associative min-plus scan. Padded reference columns get cost 0: they come after every real column,
    and column j only depends on columns <= j, so they never change a real entry.
    """
    cost = jnp.linalg.norm(gt_locations - point[None, :], axis=-1).astype(row.dtype)
    cost = jnp.where(gt_mask, cost, 0.0)
    from_above = cost + jnp.minimum(row[1:], row[:-1])
    _, new_row = jax.lax.associative_scan(_min_plus_combine, (cost, from_above))
    new_row = jnp.concatenate([jnp.full((1,), jnp.inf, row.dtype), new_row])
    return jnp.where(keep, new_row, row)


def dedup_mask(positions, valid):
    """True where VLN-CE's NDTW appends the position: valid, and different from the previous position."""
    changed = jnp.any(positions[1:] != positions[:-1], axis=-1)
    return valid & jnp.concatenate([jnp.ones((1,), bool), changed])


def dtw_distance_masked(positions, keep, gt_locations, gt_mask):
    """Exact DTW between positions[keep] and gt_locations[gt_mask] (both masks are prefixes or row-skips)."""
    def body(row, inputs):
        point, keep_row = inputs
        return dtw_row_update(row, point, gt_locations, gt_mask, keep_row), None

    row0 = dtw_row_init(gt_locations.shape[0], jnp.result_type(positions.dtype, jnp.float32))
    row, _ = jax.lax.scan(body, row0, (positions, keep))
    return dtw_read(row, gt_mask)


def dtw_read(row, gt_mask):
    """DTW value at the last real reference column."""
    return row[jnp.sum(gt_mask.astype(jnp.int32))]


def episode_metrics_jax(
    positions,
    geodesic,
    valid,
    stopped,
    gt_locations,
    gt_mask,
    success_distance: float = 3.0,
    oracle_success_distance: float = ORACLE_SUCCESS_DISTANCE,
    ndtw_distance: float = NDTW_DISTANCE,
) -> Dict[str, jnp.ndarray]:
    """Same definitions as `metrics.episode_metrics` (docs/streamvln_facts.md, "Metrics") on padded inputs.

    positions [T+1,3], geodesic [T+1], valid [T+1] (True for the reset row and each step taken, a prefix),
    stopped scalar bool, gt_locations [R,3], gt_mask [R] (all False: no gt, nDTW/SDTW are NaN).
    """
    valid = valid.astype(bool)
    dtype = jnp.result_type(positions.dtype, jnp.float32)
    num_valid = jnp.sum(valid.astype(jnp.int32))
    last = jnp.maximum(num_valid - 1, 0)
    final = geodesic[last].astype(dtype)
    success = (jnp.asarray(stopped, bool) & (final < success_distance)).astype(dtype)
    oracle = jnp.any(valid & (geodesic < oracle_success_distance)).astype(dtype)

    step_lengths = jnp.linalg.norm(positions[1:] - positions[:-1], axis=-1)
    length = jnp.sum(jnp.where(valid[1:], step_lengths, 0.0)).astype(dtype)
    start = geodesic[0].astype(dtype)
    denominator = jnp.maximum(start, length)
    ratio = jnp.where(denominator > 0, start / jnp.where(denominator > 0, denominator, 1.0), 1.0)
    spl = jnp.where(success > 0, ratio, 0.0)

    dtw = dtw_distance_masked(positions, dedup_mask(positions, valid), gt_locations, gt_mask)
    num_reference = jnp.sum(gt_mask.astype(jnp.int32))
    has_gt = num_reference > 0
    ndtw_defined = jnp.exp(-dtw / (jnp.maximum(num_reference, 1) * ndtw_distance))
    ndtw = jnp.where(has_gt, ndtw_defined, jnp.nan)
    sdtw = jnp.where(has_gt, success * ndtw_defined, jnp.nan)  # NaN without gt, as 0 * NaN is in NumPy

    return {
        "distance_to_goal": final,
        "success": success,
        "oracle_success": oracle,
        "spl": spl.astype(dtype),
        "ndtw": ndtw.astype(dtype),
        "sdtw": sdtw.astype(dtype),
        "path_length": length,
        "steps": last,
        "oracle_navigation_error": jnp.min(jnp.where(valid, geodesic, jnp.inf)).astype(dtype),
    }
