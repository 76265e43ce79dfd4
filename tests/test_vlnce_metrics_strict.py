"""Metrics on an unreachable goal (start and goal on disconnected navmesh islands: an infinite geodesic) and the
strict-JSON form of a metrics dict, against values worked out by hand here."""

import json
import math

import numpy as np

from streamvln_jax.vlnce.metrics import episode_metrics, format_summary, json_metrics, summarize

POSITIONS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.25], [0.0, 0.0, -0.5]])
GT = [[0.0, 0.0, 0.0], [0.0, 0.0, -0.5]]


def test_an_unreachable_goal_scores_zero_and_its_undefined_values_become_null():
    m = episode_metrics(POSITIONS, [math.inf] * 3, True, GT)
    assert (m["success"], m["oracle_success"], m["spl"], m["sdtw"]) == (0.0, 0.0, 0.0, 0.0)
    assert math.isinf(m["distance_to_goal"]) and math.isinf(m["oracle_navigation_error"])
    # DTW of the walk against GT: 0 + 0.25 (its middle point to either end) + 0
    assert m["ndtw"] == math.exp(-0.25 / (2 * 3.0))
    strict = json_metrics(m)
    assert strict["distance_to_goal"] is None and strict["oracle_navigation_error"] is None
    assert strict["steps"] == 2 and strict["path_length"] == 0.5
    json.dumps(strict, allow_nan=False)  # raises on NaN / Infinity
    assert json_metrics(episode_metrics(POSITIONS, [4.0, 3.5, 2.0], True))["ndtw"] is None  # no _gt path


def test_the_summary_counts_unreachable_goals_apart_and_leaves_them_out_of_ne_only():
    reachable = json_metrics(episode_metrics(POSITIONS, [2.5, 2.25, 2.0], True, GT))
    unreachable = json_metrics(episode_metrics(POSITIONS, [math.inf] * 3, True, GT))
    summary = summarize([{"metrics": reachable}, {"metrics": unreachable}])
    assert summary["episodes"] == 2 and summary["unreachable_episodes"] == 1
    assert summary["distance_to_goal"] == 2.0 and summary["oracle_navigation_error"] == 2.0
    assert summary["success"] == 0.5 and summary["spl"] == 0.5 * (2.5 / 2.5)  # L* 2.5 = max(L*, P 0.5)
    assert summary["ndtw_episodes"] == 2
    assert "unreachable goal 1 (not in NE)" in format_summary(summary)
    assert "unreachable_episodes" not in summarize([{"metrics": reachable}])
