"""The Habitat worker against real habitat-lab 0.2.4: its habitat.Env, the VLN-v0 task, the R2RVLN-v1 reader on
the real R2R-CE val_seen split, the benchmark config and StreamVLN's, the DistanceToGoal / Success / SPL measures,
with tests/habitat_stub standing in for habitat-sim (import-time placeholders for habitat_sim and magnum, and a
flat-floor simulator registered as the config's Sim-v0). A scripted policy server speaks the real protocol. Our
metrics equal habitat's measures, no placeholder is used at run time, only the run's scenes load, failures are
recorded while the rank goes on, a killed worker resumes without repeating or losing an episode, the test split
gives the leaderboard file, an unreachable goal gives strict JSON. .ci/run runs this file in its Python 3.9 venv
with habitat-lab installed; elsewhere it skips."""

import gzip
import json
import math
import re
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
HERE = os.path.dirname(os.path.abspath(__file__))
STUB = os.path.join(HERE, "habitat_stub")
sys.path.insert(0, STUB)
pytest.importorskip("habitat.core.env", reason="habitat-lab 0.2.4 is not installed in this Python (.ci/run "
                    "installs it in its Python 3.9 venv: pip install habitat-lab==0.2.420230405)")

import habitat_placeholders  # noqa: E402
import stub_simulator  # noqa: E402  (registers the flat-floor simulator as Sim-v0)
from omegaconf.errors import ReadonlyConfigError  # noqa: E402

from streamvln_jax.client import habitat_worker as worker  # noqa: E402
from streamvln_jax.client import protocol  # noqa: E402
from streamvln_jax.client.policy_client import PolicyClient  # noqa: E402
from streamvln_jax.errors import UserError  # noqa: E402
from streamvln_jax.vlnce import results as results_mod  # noqa: E402
from streamvln_jax.vlnce.camera import pinhole  # noqa: E402
from streamvln_jax.vlnce.episodes import load_episodes, write_r2r  # noqa: E402
from streamvln_jax.vlnce.submission import R2R_PREDICTIONS, RXR_PREDICTIONS, heading  # noqa: E402

from policy_servers import ProtocolServer, StepFailed  # noqa: E402

REAL = os.path.join(HERE, "..", "..", "shared", "real", "r2r_vlnce_v1-3", "val_seen")
VAL_SEEN = os.path.join(REAL, "val_seen.json.gz")
STREAMVLN_CONFIG = os.path.join(STUB, "configs", "streamvln_vln_r2r.yaml")
pytestmark = pytest.mark.skipif(not os.path.isfile(VAL_SEEN),
                                reason=f"the real R2R-CE val_seen split is not at {REAL} (see shared/real/README.md)")

SCRIPT = [[1, 1, 2, 1], [3, 1, 1], [1, 0]]  # each episode's turns: 9 actions, 6 forwards, the last STOP
FORWARDS_BEFORE_STOP = 6
MEASURES = ("distance_to_goal", "success", "spl", "oracle_success", "oracle_navigation_error")


class ScriptedServer(ProtocolServer):
    """Every episode gets SCRIPT's turns in order (then STOP); a step whose session's instruction contains
    `fail_text` gets an error reply."""

    model = "scripted"
    max_sessions = 64

    def __init__(self, delay: float = 0.0):
        self.fail_text = None
        self.drop_at_step = None  # drop the connection once, at this many step requests received
        super().__init__(delay)

    def withhold(self):
        if self.drop_at_step is not None and sum(m["type"] == "step" for m in self.received) == self.drop_at_step:
            self.drop_at_step = None
            return "drop"
        return None

    def actions(self, state, request):
        if self.fail_text and self.fail_text in state["instruction"]:
            raise StepFailed("scripted failure")
        turn = state["steps"]
        return SCRIPT[turn] if turn < len(SCRIPT) else [0]


@pytest.fixture()
def server():
    s = ScriptedServer()
    yield s
    s.close()


@pytest.fixture(scope="module")
def small_split(tmp_path_factory):
    """The first 10 episodes of the real split (with their _gt entries) as a split of their own: the tests
    that run the worker's main several times load this instead of all 778 episodes each time."""
    with gzip.open(VAL_SEEN, "rt") as handle:
        words = json.load(handle)["instruction_vocab"]["word_list"]
    path, _ = write_r2r(str(tmp_path_factory.mktemp("small")), "val_seen", first_episodes(10), words)
    return os.path.dirname(path)


def first_episodes(n):
    """The first n episodes of the real split in the worker's order (scenes sorted)."""
    return worker.shard_episodes(load_episodes(VAL_SEEN), 0, 1)[:n]


def make_adapter(episodes, max_steps=None, path=VAL_SEEN, scored=True, config=None, settings="streamvln"):
    return worker.HabitatAdapter(episodes, path, "val_seen", None, config, "R2RVLN-v1", scored, max_steps, settings)


def args_for(out, server_url, *extra, split_dir=REAL):
    return ["--episodes", os.path.join(split_dir, "{split}.json.gz"), "--split", "val_seen", "--server", server_url,
            "--out", out, "--reconnect", "0", *extra]


def expected_end(episode, turn_degrees=15.0):
    """Where SCRIPT leaves the agent on a flat floor: turns about +y, forwards of 0.25 m."""
    x, y, z, w = episode.start_rotation
    yaw = 2.0 * math.atan2(y, w)  # start rotations are yaw-only
    position = np.array(episode.start_position, np.float64)
    for action in [a for turn in SCRIPT for a in turn]:
        if action == 1:
            position += 0.25 * np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])
        elif action in (2, 3):
            yaw += math.radians(turn_degrees if action == 2 else -turn_degrees)
    return position, yaw


def refused(code, capsys, pattern):
    """The worker returned the user-error exit code, its stderr ending in one `error:` line matching `pattern`."""
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error: ")]
    assert code == 2 and len(errors) == 1 and re.match("error: " + pattern, errors[0]), (code, errors)


def strict_json(text):
    """json.loads that refuses NaN and Infinity, as a strict JSON reader does."""
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")
    return json.loads(text, parse_constant=refuse)


def test_the_real_config_gets_streamvlns_settings_and_only_the_runs_scenes_load():
    split_scenes = [e.scene_id for e in load_episodes(VAL_SEEN)]
    episodes = [e for e in first_episodes(40) if e.scene_id != split_scenes[0]][:2]
    assert episodes[0].scene_id != split_scenes[0]  # habitat.Env would load the split's first scene at build
    del stub_simulator.LOADED_SCENES[:]
    sim = make_adapter(episodes)
    hab = sim.env._config  # habitat.Env keeps the config's `habitat` node
    assert (hab.simulator.turn_angle, hab.simulator.forward_step_size, hab.environment.max_episode_steps) == \
        (15, 0.25, 500)
    for name in ("rgb_sensor", "depth_sensor"):
        sensor = hab.simulator.agents.main_agent.sim_sensors[name]
        assert (sensor.height, sensor.width, sensor.hfov, list(sensor.position)) == (480, 640, 79, [0, 1.25, 0])
    assert hab.task.measurements.success.success_distance == 3.0
    assert hab.environment.iterator_options.shuffle is False and hab.simulator.habitat_sim_v0.allow_sliding
    with pytest.raises(ReadonlyConfigError):
        hab.simulator.turn_angle = 30  # omegaconf: read-only outside read_write
    for episode in episodes:
        sim.reset(episode)
    sim.close()
    assert {os.path.basename(s) for s in stub_simulator.LOADED_SCENES} == {os.path.basename(episodes[0].scene_id)}


def test_the_rxr_habitat_preset_is_the_challenges_camera_and_motion():
    episode = first_episodes(1)[0]
    sim = make_adapter([episode], settings="rxr-habitat")
    hab = sim.env._config
    agent = hab.simulator.agents.main_agent
    assert (hab.simulator.turn_angle, hab.simulator.habitat_sim_v0.allow_sliding, agent.height, agent.radius) == \
        (30, False, 0.88, 0.18)
    depth = agent.sim_sensors.depth_sensor
    assert (depth.min_depth, depth.max_depth, list(depth.position), depth.hfov) == (0.5, 5.0, [0, 0.88, 0], 79)
    obs = sim.reset(episode)
    for action in [a for turn in SCRIPT for a in turn]:
        obs = sim.step(action)
    end, yaw = expected_end(episode, turn_degrees=30.0)
    np.testing.assert_allclose(sim.env.sim.get_agent_state().position, end, atol=1e-4)
    _, metres, _ = sim.frame(obs)
    focal = pinhole(480, 640, 79)[0, 0]
    assert metres[-1, 320] == pytest.approx(0.88 * focal / 239.5, abs=1e-5)  # the floor, 0.88 m below
    assert metres[0, 320] == pytest.approx(5.0, abs=1e-6)  # the sky, clipped at max_depth
    sim.close()


def test_metrics_equal_habitats_measures_with_streamvlns_config_and_no_placeholder_runs(server):
    """StreamVLN's config names OracleSuccess and OracleNavigationError, which the worker registers."""
    episodes = first_episodes(3)
    before = len(habitat_placeholders.TOUCHED)
    sim = make_adapter(episodes, config=STREAMVLN_CONFIG)
    assert list(sim.env._config.task.measurements) == list(MEASURES)
    with PolicyClient(server.url, timeout=10) as client:
        for episode in episodes:
            record = worker.run_episode(client, sim, episode)
            assert record["actions"] == [a for turn in SCRIPT for a in turn]  # STOP ended it
            assert record["steps"] == 9 and sim.env.episode_over
            end, _ = expected_end(episode)
            np.testing.assert_allclose(sim.env.sim.get_agent_state().position, end, atol=1e-4)
            habitat_metrics = sim.env.get_metrics()
            for key in MEASURES:
                assert record["metrics"][key] == pytest.approx(habitat_metrics[key], abs=1e-6), key
            assert record["metrics"]["path_length"] == pytest.approx(0.25 * FORWARDS_BEFORE_STOP, abs=1e-4)
            assert record["metrics"]["ndtw"] is not None  # the _gt file beside the split was found
    sim.close()
    assert habitat_placeholders.TOUCHED[before:] == []  # habitat-sim's names are never used at run time
    opens = [m for m in server.received if m["type"] == "open"]
    assert len(opens) == 1 and opens[0]["image_size"] == [480, 640]
    np.testing.assert_allclose(protocol.decode_intrinsics(opens[0]["intrinsics"]), pinhole(480, 640, 79))
    steps = [m for m in server.received if m["type"] == "step"]
    first_pose = protocol.decode_pose(steps[0]["pose"])  # camera 1.25 m above the start, OpenCV axes
    np.testing.assert_allclose(first_pose[:3, 3], np.add(episodes[0].start_position, [0, 1.25, 0]), atol=1e-5)
    depth = protocol.decode_depth(steps[0]["depth"])  # uint16 mm; the floor 1.25 m below, the sky at max_depth
    focal = pinhole(480, 640, 79)[0, 0]
    assert depth.shape == (480, 640) and abs(int(depth[-1, 320]) - 1250 * focal / 239.5) <= 1
    assert (depth[:240] == 10000).all()


def test_a_measure_no_module_registers_stops_the_worker_before_the_first_episode(tmp_path):
    text = open(STREAMVLN_CONFIG).read().replace("      oracle_navigation_error:\n        type: OracleNavigationError",
                                                 "      ndtw:\n        type: NDTW")
    config = tmp_path / "vln_r2r_ndtw.yaml"
    config.write_text(text)
    with pytest.raises(UserError) as raised:
        make_adapter(first_episodes(1), config=str(config))
    message = str(raised.value)
    assert "\n" not in message and "habitat.task.measurements.ndtw.type is the measure 'NDTW'" in message
    assert "--habitat-import" in message


def test_an_unreachable_goal_scores_zero_counts_apart_and_every_file_stays_strict_json(server, tmp_path,
                                                                                       monkeypatch, small_split):
    episodes = first_episodes(2)
    episodes = [episodes[0], next(e for e in first_episodes(10) if e.goal_position != episodes[0].goal_position)]
    goal = np.asarray(episodes[0].goal_position)
    # the first episode's goal alone on its own navmesh island
    monkeypatch.setattr(stub_simulator, "island_of", lambda p: int(np.linalg.norm(np.asarray(p) - goal) < 1e-3))
    sim = make_adapter(episodes[:1], config=STREAMVLN_CONFIG)
    with PolicyClient(server.url, timeout=10) as client:
        record = worker.run_episode(client, sim, episodes[0])
    measures = sim.env.get_metrics()
    sim.close()
    assert math.isinf(measures["distance_to_goal"]) and math.isnan(measures["spl"])  # habitat's SPL: 0 * inf / inf
    m = record["metrics"]
    assert m["distance_to_goal"] is None and m["oracle_navigation_error"] is None
    assert (m["success"], m["oracle_success"], m["spl"], m["sdtw"]) == (0.0, 0.0, 0.0, 0.0)
    assert 0.0 < m["ndtw"] <= 1.0
    out = str(tmp_path / "out")
    ids = ",".join(e.episode_id for e in episodes)
    assert worker.main(args_for(out, server.url, "--episode-ids", ids, "--habitat-config", STREAMVLN_CONFIG,
                                "--no-progress", split_dir=small_split)) == 0
    for name in os.listdir(out):
        if name.endswith(".jsonl"):
            records = [strict_json(line) for line in open(os.path.join(out, name))]
    assert [r["metrics"]["distance_to_goal"] is None for r in records] == [True, False]
    summary = worker.merge_results(out)
    assert summary["unreachable_episodes"] == 1 and summary["episodes"] == 2
    assert summary["distance_to_goal"] == pytest.approx(records[1]["metrics"]["distance_to_goal"], abs=1e-12)
    assert summary["spl"] == pytest.approx(records[1]["metrics"]["spl"] / 2, abs=1e-12)
    assert "unreachable goal 1 (not in NE)" in worker.format_summary(summary)


def test_failures_are_recorded_the_rank_goes_on_and_reruns_never_crash(server, tmp_path, capsys, small_split):
    out = str(tmp_path / "out")
    episodes = first_episodes(3)
    server.fail_text = episodes[1].instruction
    assert worker.main(args_for(out, server.url, "--limit", "3", split_dir=small_split)) == 0
    records = worker.read_results(out)
    assert [r["episode_id"] for r in records] == [e.episode_id for e in episodes]
    assert records[1]["metrics"] is None and "ServerError" in records[1]["error"] and "scripted failure" in \
        records[1]["error"]
    assert records[0]["metrics"] and records[2]["metrics"]  # the episode after the failure ran
    err = capsys.readouterr().err
    assert err.count("[rank 0] ") == 4 and "2/3 episode" in err and "FAILED" in err  # a line per episode
    # A rerun of the finished rank: nothing to do, no crash; --retry-failed runs only the failed one.
    assert worker.main(args_for(out, server.url, "--limit", "3", split_dir=small_split)) == 0
    assert len(worker.read_results(out)) == 3
    assert "0 to run" in capsys.readouterr().err
    server.fail_text = None
    assert worker.main(args_for(out, server.url, "--limit", "3", "--retry-failed",
                                split_dir=small_split)) == 0
    assert len(worker.read_results(out)) == 4
    summary = worker.merge_results(out)
    assert summary["episodes"] == 3 and "failed_episodes" not in summary
    merged = worker.read_results(out)
    assert [r["episode_id"] for r in merged] == [e.episode_id for e in episodes] and not any(
        r.get("error") for r in merged)


def test_scene_names_restrict_what_the_simulator_loads(server, tmp_path):
    scenes = sorted({e.scene_name for e in load_episodes(VAL_SEEN)})
    wanted = scenes[-1]
    del stub_simulator.LOADED_SCENES[:]
    assert worker.main(args_for(str(tmp_path / "out"), server.url, "--scene-names", wanted, "--limit", "2",
                                "--no-progress")) == 0
    assert stub_simulator.LOADED_SCENES and {os.path.basename(os.path.dirname(s))
                                             for s in stub_simulator.LOADED_SCENES} == {wanted}


def test_merge_refuses_while_a_rank_is_writing_and_fsyncs(tmp_path, monkeypatch):
    out = str(tmp_path)
    writer = results_mod.ResultWriter(results_mod.results_path(out, 0, 2))
    writer.write({"scene_id": "a", "episode_id": "1", "metrics": {"success": 1.0}})
    holder = f"pid {os.getpid()} on {socket.gethostname()}"
    with pytest.raises(UserError, match=f"still being written by {holder}"):
        results_mod.merge_results(out)
    with pytest.raises(UserError, match=f"being written by {holder}"):
        results_mod.ResultWriter(results_mod.results_path(out, 0, 2))  # the same rank twice
    writer.close()
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.path.realpath(f"/proc/self/fd/{fd}")),
                                                 real_fsync(fd)))
    assert results_mod.merge_results(out)["episodes"] == 1
    assert any(".tmp" in p for p in synced)  # the new results file was fsynced before it replaced the old one
    assert sorted(os.listdir(out)) == ["results.jsonl", "summary.json"]


def run_worker_subprocess(out, url, split_dir, *extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([STUB, os.path.dirname(HERE)]))
    return subprocess.Popen([sys.executable, "-m", "streamvln_jax.client.habitat_worker",
                             *args_for(out, url, "--no-progress", "--habitat-import", "stub_simulator", *extra,
                                       split_dir=split_dir)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_killed_worker_resumes_without_repeating_or_losing_an_episode(tmp_path, small_split):
    server = ScriptedServer(delay=0.05)
    out = str(tmp_path / "out")
    path = os.path.join(out, worker.RESULTS)
    try:
        process = run_worker_subprocess(out, server.url, small_split, "--limit", "6")
        deadline = time.time() + 120
        while time.time() < deadline and process.poll() is None:
            if os.path.isfile(path) and open(path).read().count("\n") >= 2:
                break
            time.sleep(0.01)
        assert process.poll() is None, process.communicate()
        process.send_signal(signal.SIGKILL)
        process.wait()
        killed_with = [r["episode_id"] for r in worker.read_results(out)]
        assert 2 <= len(killed_with) < 6
        process = run_worker_subprocess(out, server.url, small_split, "--limit", "6")
        stdout, stderr = process.communicate(timeout=120)
        assert process.returncode == 0, stderr
    finally:
        server.close()
    ids = [r["episode_id"] for r in worker.read_results(out)]
    assert ids[: len(killed_with)] == killed_with  # the rerun appended, kept what was there
    assert sorted(ids) == sorted(e.episode_id for e in first_episodes(6))  # none lost, none twice
    assert all(r["steps"] == 9 for r in worker.read_results(out))
    assert worker.merge_results(out)["episodes"] == 6  # the killed worker's lock is not held any more


def write_test_split(tmp_path, n):
    """The real val_seen episodes with goals and reference_path removed: the R2R-CE test split's format."""
    episodes = first_episodes(n)
    for e in episodes:
        e.has_goal = False
    with gzip.open(VAL_SEEN, "rt") as handle:
        words = json.load(handle)["instruction_vocab"]["word_list"]
    path, gt = write_r2r(str(tmp_path / "data"), "test", episodes, words)
    os.remove(gt)
    return path, episodes


def test_the_test_split_loads_without_goals_and_runs_to_the_leaderboard_file(server, tmp_path, capsys):
    path, episodes = write_test_split(tmp_path, 3)
    with gzip.open(path, "rt") as handle:
        raw = json.load(handle)["episodes"]
    assert not any("goals" in r or "reference_path" in r for r in raw)
    loaded = load_episodes(path)
    assert [e.has_goal for e in loaded] == [False] * 3
    assert all(e.goal_position == [] and e.reference_path == [] and math.isnan(e.goal_radius) for e in loaded)
    with pytest.raises(ValueError, match="Argument 'goals' must be set"):  # why the worker hands habitat a copy
        make_adapter(loaded, path=path, scored=False)
    out = str(tmp_path / "out")
    args = ["--episodes", os.path.join(os.path.dirname(path), "{split}.json.gz"), "--split", "test",
            "--server", server.url, "--out", out, "--reconnect", "0", "--no-progress"]
    assert worker.main(args) == 0
    records = worker.read_results(out)
    assert [r["metrics"] for r in records] == [None] * 3
    predictions = strict_json(open(os.path.join(out, R2R_PREDICTIONS)).read())
    assert sorted(predictions) == sorted(e.episode_id for e in episodes)
    assert not os.path.exists(os.path.join(out, RXR_PREDICTIONS))  # R2R episodes have no RxR instruction_id
    for episode in episodes:
        entries = predictions[episode.episode_id]
        assert len(entries) == 9 + 1  # the start pose, then one entry per step
        assert [e["stop"] for e in entries] == [False] * 9 + [True]
        np.testing.assert_allclose(entries[0]["position"], episode.start_position, atol=1e-5)
        end, yaw = expected_end(episode)
        np.testing.assert_allclose(entries[-1]["position"], end, atol=1e-4)
        assert math.cos(entries[-1]["heading"] - yaw) == pytest.approx(1.0, abs=1e-9)
        assert -math.pi <= entries[-1]["heading"] <= math.pi
    worker.merge_results(out)
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["episodes"] == 0 and summary["unscored_episodes"] == 3
    # Asking for metrics on such episodes is a clear error, not a crash (the simulator is not in the client
    # distribution; the main suite runs this part).
    gridworld_worker = pytest.importorskip("streamvln_jax.sim.worker",
                                           reason="streamvln_jax.sim is not in the client distribution")
    capsys.readouterr()
    refused(gridworld_worker.main(args[:-1] + ["--sim", "gridworld", "--scenes", str(tmp_path)]), capsys,
            ".*has no 'goals'.*cannot be computed")


def test_heading_is_the_left_positive_yaw_from_minus_z():
    for yaw in np.linspace(-3.1, 3.1, 13):
        quat = [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]
        assert heading(quat) == pytest.approx(yaw, abs=1e-9)
        assert heading([-q for q in quat]) == pytest.approx(yaw, abs=1e-9)  # q and -q are one rotation


def test_a_lost_connection_reconnects_and_resumes(server, tmp_path, capsys, small_split):
    out = str(tmp_path / "out")
    server.drop_at_step = 5  # in the second episode (3 model calls per episode)
    assert worker.main(args_for(out, server.url, "--limit", "3", "--reconnect", "1", "--reconnect-wait",
                                "0", split_dir=small_split)) == 0
    assert "lost the server" in capsys.readouterr().err
    records = worker.read_results(out)
    assert [r["episode_id"] for r in records] == [e.episode_id for e in first_episodes(3)]  # none twice
    assert all(r["steps"] == 9 and not r.get("error") for r in records)
    server.close()
    capsys.readouterr()
    refused(worker.main(args_for(str(tmp_path / "other"), server.url, "--limit", "1", split_dir=small_split)),
            capsys, ".*unreachable.*rerun the same command to resume")


def test_a_rerun_by_another_producer_is_refused_and_overwrite_moves_the_old_results_aside(server, tmp_path,
                                                                                         capsys, small_split):
    out = str(tmp_path / "out")
    assert worker.main(args_for(out, server.url, "--limit", "1", split_dir=small_split)) == 0
    capsys.readouterr()
    refused(worker.main(args_for(out, server.url, "--limit", "2", "--max-steps", "5", split_dir=small_split)), capsys,
            r".*holds the results of another run \(policy scripted\); this run differs in settings\.max_steps "
            r"\(None there, 5 now\)")
    assert len(worker.read_results(out)) == 1  # nothing written by the refused run
    assert worker.main(args_for(out, server.url, "--limit", "1", "--max-steps", "5", "--overwrite",
                                split_dir=small_split)) == 0
    with open(os.path.join(str(tmp_path), "out.old-1", "provenance.json")) as f:
        assert json.load(f)["producer"]["settings"]["max_steps"] is None  # the old results, moved aside whole
    assert len(worker.read_results(os.path.join(str(tmp_path), "out.old-1"))) == 1
    summary = worker.merge_results(out)
    with open(os.path.join(out, worker.SUMMARY)) as f:
        assert json.load(f) == summary  # strict JSON: an undefined mean is null
    assert summary["producer"]["policy"] == "scripted" and summary["producer"]["settings"]["max_steps"] == 5
    assert summary["episodes"] == 1 and summary["undefined_values"] == 0
