"""Both leaderboard files from one per-step pose log (streamvln_jax.vlnce.submission), compared with a plain
re-implementation of each format written here: R2R-CE's predictions.json and RxR-Habitat's predictions.jsonl.
JAX-free: .ci/run runs this file under Python 3.9 too."""

import json
import math
import random

from streamvln_jax.vlnce.results import ResultWriter, results_path
from streamvln_jax.vlnce.submission import (R2R_PREDICTIONS, RXR_PREDICTIONS, path_entry, write_leaderboard_files)


def pose_log(rng, steps):
    """A walk as habitat logs it: the start pose, then one entry per step; turns leave the position as it is."""
    x, z, yaw = rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi)
    log = []
    for step in range(steps + 1):
        action = 0 if step == steps else rng.choice([1, 1, 2, 3])
        if step and action == 1:
            x, z = x - 0.25 * math.sin(yaw), z - 0.25 * math.cos(yaw)
        elif step and action in (2, 3):
            yaw += math.radians(30 if action == 2 else -30)
        quat = [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]
        log.append(path_entry([x, 0.17, z], quat, stop=step == steps))
    return log


def plain_r2r(records):
    return {str(r["episode_id"]): r["path"] for r in records}


def plain_rxr(records):
    lines = []
    for r in records:
        path = []
        for entry in r["path"]:
            if not path or path[-1] != entry["position"]:
                path.append(entry["position"])
        lines.append({"instruction_id": int(r["instruction_id"]), "path": path})
    return sorted(lines, key=lambda line: line["instruction_id"])


def test_both_files_from_one_pose_log_equal_a_plain_reimplementation(tmp_path):
    rng = random.Random(0)
    languages = ["en-US", "en-IN", "hi-IN", "te-IN"]
    records = [{"scene_id": f"s{i % 3}", "episode_id": str(900 - i), "instruction_id": str(rng.randrange(10**6)),
                "language": languages[i % 4], "metrics": None, "steps": 12, "path": pose_log(rng, 12)}
               for i in range(10)]
    failed = {"scene_id": "s9", "episode_id": "5", "instruction_id": "7", "metrics": None, "error": "Timeout"}
    with ResultWriter(results_path(str(tmp_path), 0, 2)) as w0, ResultWriter(results_path(str(tmp_path), 1, 2)) as w1:
        for i, record in enumerate(records + [failed]):
            (w0 if i % 2 else w1).write(record)
    written = write_leaderboard_files(str(tmp_path))
    assert [p.rsplit("/", 1)[1] for p in written] == [R2R_PREDICTIONS, RXR_PREDICTIONS]
    assert json.load(open(written[0])) == plain_r2r(records)
    lines = [json.loads(line) for line in open(written[1])]
    assert lines == plain_rxr(records)  # every language in the one file, sorted, no failed episode
    assert all(len(line["path"]) < 13 for line in lines)  # turns repeat a position: dropped
    assert [line["instruction_id"] for line in lines] == sorted(int(r["instruction_id"]) for r in records)


def test_r2r_episodes_give_only_the_r2r_file_and_a_run_without_poses_gives_none(tmp_path):
    rng = random.Random(1)
    with ResultWriter(results_path(str(tmp_path), 0, 1)) as writer:
        writer.write({"scene_id": "s", "episode_id": "3", "metrics": None, "steps": 4, "path": pose_log(rng, 4)})
    assert [p.rsplit("/", 1)[1] for p in write_leaderboard_files(str(tmp_path))] == [R2R_PREDICTIONS]
    assert write_leaderboard_files(str(tmp_path / "empty")) == []
