"""NumPy VLN-CE metrics on hand-computed cases and DTW against dtw-python / fastdtw
(docs/streamvln_facts.md, "Metrics")."""

import math

import numpy as np
import pytest

from streamvln_jax.vlnce.metrics import dedup_positions, dtw_distance, episode_metrics, format_summary, summarize


def line_x(xs):
    return np.array([[x, 0.0, 0.0] for x in xs])


def plain_dtw(a, b):
    """Textbook O(N*M) double loop, the obviously-correct reference."""
    n, m = len(a), len(b)
    table = [[math.inf] * (m + 1) for _ in range(n + 1)]
    table[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost = math.dist(a[i - 1], b[j - 1])
            table[i][j] = cost + min(table[i - 1][j], table[i][j - 1], table[i - 1][j - 1])
    return table[n][m]


def test_straight_path_to_goal_and_stop():
    # four 0.25 m forward steps along -z, then STOP (the position repeats); goal 3.5 m ahead
    positions = np.array([[0.0, 0.0, -0.25 * k] for k in [0, 1, 2, 3, 4, 4]])
    geodesic = 3.5 - np.abs(positions[:, 2])
    m = episode_metrics(positions, geodesic, stopped=True, gt_locations=positions[:5])
    assert m["steps"] == 5
    assert m["distance_to_goal"] == pytest.approx(2.5)
    assert m["path_length"] == pytest.approx(1.0)
    assert (m["success"], m["oracle_success"]) == (1.0, 1.0)
    assert m["spl"] == pytest.approx(3.5 / 3.5)
    assert m["ndtw"] == pytest.approx(1.0) and m["sdtw"] == pytest.approx(1.0)
    assert m["oracle_navigation_error"] == pytest.approx(2.5)


@pytest.mark.parametrize("final, expected", [(2.99, 1.0), (3.0, 0.0), (3.01, 0.0)])
def test_success_threshold_is_strict(final, expected):
    positions = line_x([0.0, 1.0, 1.0])
    geodesic = np.array([final + 1.0, final, final])
    m = episode_metrics(positions, geodesic, stopped=True, gt_locations=None)
    assert m["success"] == expected and m["oracle_success"] == expected
    assert m["spl"] == pytest.approx(expected * (final + 1.0) / max(final + 1.0, 1.0))
    assert math.isnan(m["ndtw"]) and math.isnan(m["sdtw"])


def test_no_stop_at_step_limit_is_not_success():
    positions = line_x(np.linspace(0.0, 4.0, 17))
    geodesic = 5.0 - positions[:, 0]
    m = episode_metrics(positions, geodesic, stopped=False)
    assert m["distance_to_goal"] == pytest.approx(1.0)
    assert (m["success"], m["spl"], m["oracle_success"]) == (0.0, 0.0, 1.0)
    assert m["steps"] == 16


def test_start_inside_goal_radius_counts_for_oracle_success():
    positions = line_x([0.0, 1.0, 2.0, 2.0])
    geodesic = np.array([2.0, 3.0, 4.0, 4.0])
    m = episode_metrics(positions, geodesic, stopped=True)
    assert (m["success"], m["oracle_success"], m["spl"]) == (0.0, 1.0, 0.0)
    # stopping at once on the start: L* = P = 0 is defined as SPL = success
    still = episode_metrics(line_x([0.0, 0.0]), [0.0, 0.0], stopped=True)
    assert (still["success"], still["spl"], still["path_length"]) == (1.0, 1.0, 0.0)


def test_repeated_positions_are_deduplicated_for_ndtw():
    # two turns in place 1 m from the single reference point: DTW = 1 (not 2) after dedup, |R| = 1
    positions = line_x([1.0, 1.0, 1.0])
    m = episode_metrics(positions, [1.0, 1.0, 1.0], stopped=True, gt_locations=[[0.0, 0.0, 0.0]])
    assert m["ndtw"] == pytest.approx(math.exp(-1.0 / 3.0))
    assert m["sdtw"] == pytest.approx(m["ndtw"])
    assert len(dedup_positions(line_x([0, 0, 1, 1, 0]))) == 3  # only consecutive repeats are dropped


def test_overshoot_and_return():
    positions = line_x([0.0, 1.0, 2.0, 3.0, 2.0, 2.0])  # passes the goal at x=2, comes back, STOP
    geodesic = np.abs(positions[:, 0] - 2.0)
    m = episode_metrics(positions, geodesic, stopped=True, gt_locations=line_x([0.0, 1.0, 2.0]))
    assert m["path_length"] == pytest.approx(4.0)
    assert m["spl"] == pytest.approx(2.0 / 4.0)
    assert m["ndtw"] == pytest.approx(math.exp(-1.0 / (3 * 3.0)))  # only x=3 costs 1 m
    assert m["distance_to_goal"] == 0.0 and m["success"] == 1.0


def test_path_length_is_euclidean_3d_including_y():
    positions = np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.4], [0.0, 0.3, 0.4]])
    m = episode_metrics(positions, [1.0, 1.0, 1.0], stopped=True)
    assert m["path_length"] == pytest.approx(0.5)


def random_vln_path(rng, n):
    """A wandering path of 0.25 m steps on a floor, heading changing by ±15° multiples."""
    heading = np.cumsum(rng.choice([-1, 0, 0, 1], size=n) * np.pi / 12)
    steps = 0.25 * np.stack([np.sin(heading), np.zeros(n), -np.cos(heading)], axis=1)
    return np.cumsum(steps, axis=0) + rng.normal(0.0, 0.01, size=(n, 3))


def test_dtw_matches_plain_loop_dtw_python_and_bounds_fastdtw():
    dtw_package = pytest.importorskip("dtw")
    fastdtw_package = pytest.importorskip("fastdtw")
    from scipy.spatial.distance import euclidean

    rng = np.random.default_rng(0)
    worst_fast_gap = 0.0
    for _ in range(12):
        a, b = random_vln_path(rng, rng.integers(2, 60)), random_vln_path(rng, rng.integers(1, 40))
        ours = dtw_distance(a, b)
        assert ours == pytest.approx(plain_dtw(a.tolist(), b.tolist()), rel=1e-12, abs=1e-12)
        exact = dtw_package.dtw(a, b, dist_method="euclidean", step_pattern="symmetric1").distance
        assert ours == pytest.approx(exact, rel=1e-9, abs=1e-9)
        approx, _ = fastdtw_package.fastdtw(a, b, radius=1, dist=euclidean)
        assert approx >= ours - 1e-9  # fastdtw is an upper bound of the exact DTW
        nd_ours, nd_fast = math.exp(-ours / (len(b) * 3.0)), math.exp(-approx / (len(b) * 3.0))
        worst_fast_gap = max(worst_fast_gap, nd_ours - nd_fast)
    # recorded tolerance: fastdtw(radius=1) nDTW stays within 1e-2 of exact on these paths
    # (docs/streamvln_facts.md, "Metrics", measured at most 2e-4 there)
    assert worst_fast_gap < 1e-2


def test_summarize_means_ignore_nan_for_ndtw_only():
    a = episode_metrics(line_x([0.0, 1.0, 1.0]), [2.0, 1.0, 1.0], True, gt_locations=line_x([0.0, 1.0]))
    b = episode_metrics(line_x([0.0, 1.0]), [5.0, 4.0], False, gt_locations=None)
    summary = summarize([a, {"episode_id": "x", "metrics": b}])
    assert summary["episodes"] == 2
    assert summary["success"] == pytest.approx(0.5)
    assert summary["distance_to_goal"] == pytest.approx(2.5)
    assert summary["spl"] == pytest.approx(0.5 * 2.0 / 2.0)
    assert summary["ndtw"] == pytest.approx(1.0) and summary["ndtw_episodes"] == 1
    assert summary["steps"] == pytest.approx(1.5)
    assert "SR 50.0" in format_summary(summary)
    empty = summarize([])
    assert empty["episodes"] == 0 and math.isnan(empty["success"])


def test_bad_lengths_raise():
    with pytest.raises(ValueError, match="same non-zero length"):
        episode_metrics(line_x([0.0, 1.0]), [1.0], stopped=True)
