"""The eval runner: the CLI writes results/summary/video; a run killed after k episodes resumes with every
episode exactly once and the same records as an uninterrupted run; sharding; a truncated last line."""

import json
import os

import numpy as np
import pytest

from eval_helpers import all_episodes, episodes_path, scenes_dir, tiny_config
from streamvln_jax import cli
from streamvln_jax.eval import runner

ARGS = ["--policy", "oracle", "--batch", "3", "--no-progress", "sim.max_steps=100"]


def records(out):
    with open(os.path.join(out, runner.RESULTS)) as f:
        return [json.loads(line) for line in f]


def test_cli_writes_results_summary_and_video(tmp_path, capsys):
    out = str(tmp_path / "run")
    code = cli.main(["eval", "--episodes", episodes_path(), "--out", out, "--video", "1", "--limit", "2", *ARGS])
    assert code == 0
    got = records(out)
    assert len(got) == 2 and {r["episode_id"] for r in got} == {e.episode_id for e in all_episodes()[4:6]}
    for r in got:
        assert r["steps"] == len(r["actions"]) and set(r) >= {"scene_id", "episode_id", "metrics", "actions"}
    summary = json.load(open(os.path.join(out, runner.SUMMARY)))
    assert summary["episodes"] == 2
    assert summary["success"] == pytest.approx(np.mean([r["metrics"]["success"] for r in got]))
    assert "SR" in capsys.readouterr().out
    videos = os.listdir(os.path.join(out, "videos"))
    assert len(videos) == 1 and os.path.getsize(os.path.join(out, "videos", videos[0])) > 1000


def test_killed_run_resumes_each_episode_once(tmp_path):
    config = tiny_config("sim.max_steps=100")
    episodes = all_episodes()
    bundle = runner.build_policy("oracle", config, 3)
    fresh = runner.EvalOptions(out_dir=str(tmp_path / "fresh"), batch_size=3, progress=False)
    runner.run_eval(bundle, episodes, scenes_dir(), fresh)

    out = str(tmp_path / "killed")
    killed = runner.EvalOptions(out_dir=out, batch_size=3, progress=False, fail_after=4)
    with pytest.raises(RuntimeError, match="injected failure after 4"):
        runner.run_eval(bundle, episodes, scenes_dir(), killed)
    assert len(records(out)) == 4
    with open(os.path.join(out, runner.RESULTS), "a") as f:
        f.write('{"scene_id": "half a li')  # a kill in the middle of a write
    summary = runner.run_eval(bundle, episodes, scenes_dir(), runner.EvalOptions(out_dir=out, batch_size=3,
                                                                                 progress=False))
    assert summary["evaluated_now"] == len(episodes) - 4
    resumed = runner.read_results(out)
    keys = [(r["scene_id"], r["episode_id"]) for r in resumed]
    assert sorted(keys) == sorted((e.scene_id, e.episode_id) for e in episodes)  # each exactly once
    want = {(r["scene_id"], r["episode_id"]): r for r in records(fresh.out_dir)}
    for r in resumed:
        assert r == want[(r["scene_id"], r["episode_id"])]


def test_shards_cover_every_episode_once():
    episodes = all_episodes()
    shards = [runner.shard_episodes(episodes, rank, 3) for rank in range(3)]
    ids = [(e.scene_id, e.episode_id) for shard in shards for e in shard]
    assert sorted(ids) == sorted((e.scene_id, e.episode_id) for e in episodes)
    # docs/streamvln_facts.md, "Streaming inference": episodes[rank::world_size] within every scene (scenes sorted)
    scene = sorted({e.scene_id for e in episodes})[0]
    of_scene = [e for e in episodes if e.scene_id == scene]
    assert [e for e in shards[1] if e.scene_id == scene] == of_scene[1::3]
    with pytest.raises(Exception, match="--rank 3"):
        runner.shard_episodes(episodes, 3, 3)


def test_bad_policy_is_a_user_error(tmp_path, capsys):
    code = cli.main(["eval", "--episodes", episodes_path(), "--out", str(tmp_path), "--policy", str(tmp_path / "x")])
    assert code == 2 and "not 'oracle', 'random' or a checkpoint folder" in capsys.readouterr().err


@pytest.mark.parametrize("nothing_counted", [None, float("nan")])
def test_summary_line_with_no_memory_counted(capsys, nothing_counted):
    """Pruning on, episodes too short to fill the memory: the memory share is '-' (nan, or null from JSON)."""
    summary = {"episodes": 2, "distance_to_goal": 1.0, "success": 0.5, "oracle_success": 0.5, "spl": 0.4,
               "ndtw": 0.6, "memory_pruned": nothing_counted, "visual_pruned": 0.25}
    runner.print_summary(summary)
    assert "pruned: memory -  visual 25.0%" in capsys.readouterr().out
