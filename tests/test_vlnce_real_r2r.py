"""The real R2R-CE val_seen split (VLN-CE's R2R_VLNCE_v1-3_preprocessed release, read from ../shared/real,
never committed): it loads with its ground truth, the gt paths score as VLN-CE defines the metrics, the
episode filters of `eval` and of the Habitat worker select from it, and the test-split form (no goals) loads.
JAX-free (.ci/run runs it under Python 3.9 too; the `eval` CLI part skips where streamvln_jax.eval is absent)."""

import argparse
import gzip
import json
import math
import os

import numpy as np
import pytest

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.episodes import filter_episodes, load_episodes, require_goals, write_r2r
from streamvln_jax.vlnce.metrics import episode_metrics, ndtw, path_length

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "real", "r2r_vlnce_v1-3",
                    "val_seen")
VAL_SEEN = os.path.join(REAL, "val_seen.json.gz")
pytestmark = pytest.mark.skipif(not os.path.isfile(VAL_SEEN),
                                reason=f"the real R2R-CE val_seen split is not at {REAL} (see shared/real/README.md)")


@pytest.fixture(scope="module")
def episodes():
    return load_episodes(VAL_SEEN)


def test_all_778_episodes_load_with_their_ground_truth(episodes):
    assert len(episodes) == 778  # R2R_VAL_SEEN_EPISODES in habitat-lab's tests
    with gzip.open(VAL_SEEN, "rt") as handle:
        raw = json.load(handle)["episodes"]
    assert [e.episode_id for e in episodes] == [str(r["episode_id"]) for r in raw]  # ids as strings, file order
    assert all(e.gt_locations and e.gt_actions and e.gt_forward_steps for e in episodes)  # val_seen_gt attached
    assert len({e.scene_name for e in episodes}) == 53
    for e in episodes:
        assert e.has_goal and e.goal_radius == 3.0 and e.geodesic_distance > 0
        np.testing.assert_array_equal(e.reference_path[0], e.start_position)  # the path starts at the start...
        np.testing.assert_array_equal(e.reference_path[-1], e.goal_position)  # ...and ends on the goal
        np.testing.assert_array_equal(e.gt_locations[0], e.start_position)
        assert e.gt_actions[-1] == 0 and e.gt_actions.count(1) == e.gt_forward_steps  # ends with STOP
        # locations are appended only when the position changes: one per forward step
        assert len(e.gt_locations) == e.gt_forward_steps + 1


def test_gt_paths_score_as_vlnce_defines_the_metrics(episodes):
    """The oracle path of each episode, scored with L* = info.geodesic_distance (the only geodesic we have here;
    the later distances are Euclidean, a lower bound of habitat's geodesic)."""
    spls, shorter = [], 0
    for e in episodes:
        gt = np.asarray(e.gt_locations)
        euclid = np.linalg.norm(gt - np.asarray(e.goal_position), axis=1)
        distances = np.concatenate([[e.geodesic_distance], euclid[1:]])
        m = episode_metrics(gt, distances, True, e.gt_locations, 3.0)
        assert m["ndtw"] == 1.0 and m["sdtw"] == 1.0  # DTW of a path with itself is 0
        assert euclid[-1] < 0.5  # the oracle follower stops within 0.5 m of the goal: a success at 3 m
        assert m["success"] == 1.0 and m["oracle_success"] == 1.0 and m["steps"] == len(gt) - 1
        length = path_length(gt)
        assert m["path_length"] == pytest.approx(length, abs=1e-12)
        assert 0.25 * e.gt_forward_steps - 1e-5 <= length <= 1.13 * 0.25 * e.gt_forward_steps  # 3-D steps of 0.25 m
        assert m["spl"] == pytest.approx(e.geodesic_distance / max(e.geodesic_distance, length), abs=1e-12)
        if length <= e.geodesic_distance:  # it stopped short of the goal without a detour: SPL exactly 1
            assert m["spl"] == 1.0
            shorter += 1
        spls.append(m["spl"])
        # the sparse nav-graph reference path is a different, coarser curve: nDTW against the dense gt < 1
        assert 0.0 < ndtw(e.reference_path, e.gt_locations) < 1.0
    spls = np.asarray(spls)
    # measured on this split: 361 gt paths no longer than L*, SPL min 0.669, mean 0.9754
    assert shorter == 361
    assert spls.min() > 0.66 and spls.mean() == pytest.approx(0.9754, abs=1e-3)


def test_episode_filters_by_id_and_by_scene(episodes):
    picked = filter_episodes(episodes, [episodes[7].episode_id, episodes[2].episode_id])
    assert picked == [episodes[2], episodes[7]]  # file order, whatever the order asked
    scan = episodes[0].scene_name
    by_scan = filter_episodes(episodes, scenes=[scan])
    assert by_scan == [e for e in episodes if e.scene_name == scan] and len(by_scan) > 1
    assert filter_episodes(episodes, scenes=[episodes[0].scene_id]) == by_scan
    other = next(e for e in episodes if e.scene_name != scan)
    assert filter_episodes(episodes, [by_scan[0].episode_id, other.episode_id], [scan]) == [by_scan[0]]
    with pytest.raises(UserError, match="episode id.*nope"):
        filter_episodes(episodes, ["nope"])
    with pytest.raises(UserError, match="scene.*nope.*not in the episode file"):
        filter_episodes(episodes, scenes=["nope"])


def test_the_eval_cli_filters_the_real_file(episodes):
    cli = pytest.importorskip("streamvln_jax.eval.cli", reason="streamvln_jax.eval is not in the client distribution")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    scan = episodes[10].scene_name
    args = parser.parse_args(["--policy", "oracle", "--episodes", VAL_SEEN, "--scene-names", scan, "--limit", "2"])
    assert cli.select_episodes(args) == [e for e in episodes if e.scene_name == scan][:2]
    ids = [episodes[3].episode_id, episodes[700].episode_id]
    args = parser.parse_args(["--policy", "oracle", "--episodes", VAL_SEEN, "--episode-ids", ",".join(ids)])
    assert [e.episode_id for e in cli.select_episodes(args)] == ids


def test_the_test_split_form_loads_and_refuses_metrics(episodes, tmp_path):
    stripped = episodes[:5]
    for e in stripped:
        e.has_goal = False
    path, gt = write_r2r(str(tmp_path), "test", stripped, ["<pad>", "<unk>"])
    for e in stripped:
        e.has_goal = True  # the module fixture is shared
    os.remove(gt)
    loaded = load_episodes(path)
    assert [e.episode_id for e in loaded] == [e.episode_id for e in stripped]
    assert all(not e.has_goal and e.goal_position == [] and e.reference_path == [] and math.isnan(e.goal_radius)
               and e.gt_locations is None for e in loaded)
    assert [e.instruction for e in loaded] == [e.instruction for e in stripped]
    with pytest.raises(UserError, match="has no 'goals' / 'reference_path' \\(a test split\\): metrics"):
        require_goals(loaded)
    cli = pytest.importorskip("streamvln_jax.eval.cli", reason="streamvln_jax.eval is not in the client distribution")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(UserError, match="streamvln-jax eval cannot be computed"):
        cli.select_episodes(parser.parse_args(["--policy", "oracle", "--episodes", path]))
