"""The Habitat worker's real HabitatAdapter through a fake `habitat` (tests/fake_habitat: the habitat-lab 0.2.4
surface the adapter calls, over a flat floor) on real R2R-CE val_seen episodes, against a scripted policy server
that speaks the real protocol: actions applied, STOP ends the episode, our metrics equal habitat's own measures,
failures recorded while the rank goes on, a killed worker resumes without repeating or losing an episode, the
test split gives the leaderboard submission. JAX-free: .ci/run runs this file under Python 3.9 too."""

import gzip
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from websockets.sync.server import serve

HERE = os.path.dirname(os.path.abspath(__file__))
FAKE_HABITAT = os.path.join(HERE, "fake_habitat")
sys.path.insert(0, FAKE_HABITAT)

from streamvln_jax.client import habitat_worker as worker  # noqa: E402
from streamvln_jax.client import protocol  # noqa: E402
from streamvln_jax.client.policy_client import PolicyClient  # noqa: E402
from streamvln_jax.errors import UserError  # noqa: E402
from streamvln_jax.vlnce import results as results_mod  # noqa: E402
from streamvln_jax.vlnce.camera import pinhole  # noqa: E402
from streamvln_jax.vlnce.episodes import load_episodes, write_r2r  # noqa: E402
from streamvln_jax.vlnce.submission import SUBMISSION, heading  # noqa: E402

REAL = os.path.join(HERE, "..", "..", "shared", "real", "r2r_vlnce_v1-3", "val_seen")
VAL_SEEN = os.path.join(REAL, "val_seen.json.gz")
pytestmark = pytest.mark.skipif(not os.path.isfile(VAL_SEEN),
                                reason=f"the real R2R-CE val_seen split is not at {REAL} (see shared/real/README.md)")

SCRIPT = [[1, 1, 2, 1], [3, 1, 1], [1, 0]]  # the chunks of each episode: 9 actions, 6 forwards, the last STOP
FORWARDS_BEFORE_STOP = 6


class ScriptedServer:
    """A protocol-speaking policy server: every episode gets SCRIPT's chunks in turn (then STOP); a step whose
    session's instruction contains `fail_text` gets an error reply; `delay` seconds before each step reply."""

    def __init__(self, delay: float = 0.0):
        self.delay = delay
        self.fail_text = None
        self.drop_at_step = None  # drop the connection once, at this many step requests received
        self.received = []
        self.sessions = {}
        self._server = serve(self._handle, "127.0.0.1", 0, max_size=protocol.MAX_MESSAGE_BYTES, compression=None)
        self.url = f"ws://127.0.0.1:{self._server.socket.getsockname()[1]}"
        threading.Thread(target=self._server.serve_forever, daemon=True).start()

    def close(self):
        self._server.shutdown()

    def _handle(self, connection):
        for data in connection:
            request = protocol.decode_message(data)
            self.received.append(request)
            if request["type"] == "step" and self.drop_at_step is not None and \
                    sum(m["type"] == "step" for m in self.received) == self.drop_at_step:
                self.drop_at_step = None
                connection.close()
                return
            connection.send(protocol.encode_message(self._answer(request)))

    def _answer(self, request):
        kind, rid = request["type"], request.get("id")
        if kind == "open":
            session = f"s{len(self.sessions)}"
            self.sessions[session] = {"instruction": request["instruction"], "turn": 0}
            return {"type": "open_reply", "id": rid, "session": session, "image_size": request["image_size"]}
        if kind == "info":
            return {"type": "info_reply", "id": rid, "model": "scripted", "sessions_in_use": len(self.sessions),
                    "max_sessions": 64}
        state = self.sessions[request["session"]]
        if kind == "reset":
            state.update(instruction=request["instruction"], turn=0)
            return {"type": "reset_reply", "id": rid, "session": request["session"]}
        if kind == "close":
            return {"type": "close_reply", "id": rid, "session": request["session"]}
        time.sleep(self.delay)
        if self.fail_text and self.fail_text in state["instruction"]:
            return protocol.error_message(protocol.INTERNAL, "scripted failure", None, "step", rid)
        turn = state["turn"]
        state["turn"] += 1
        actions = SCRIPT[turn] if turn < len(SCRIPT) else [0]
        return {"type": "step_reply", "id": rid, "session": request["session"], "actions": actions,
                "timings": {"server_ms": 1.0}, "step": request.get("step")}


@pytest.fixture()
def server():
    s = ScriptedServer()
    yield s
    s.close()


def first_episodes(n):
    """The first n episodes of the real split in the worker's order (scenes sorted)."""
    return worker.shard_episodes(load_episodes(VAL_SEEN), 0, 1)[:n]


def make_adapter(episodes, max_steps=None, path=VAL_SEEN, scored=True):
    return worker.HabitatAdapter(episodes, path, "val_seen", None, None, "R2RVLN-v1", scored, max_steps)


def args_for(out, server_url, *extra):
    return ["--episodes", os.path.join(REAL, "{split}.json.gz"), "--split", "val_seen", "--server", server_url,
            "--out", out, "--reconnect", "0", *extra]


def expected_end(episode):
    """Where SCRIPT leaves the agent on a flat floor: turns of +-15 degrees about +y, forwards of 0.25 m."""
    x, y, z, w = episode.start_rotation
    yaw = 2.0 * math.atan2(y, w)  # start rotations are yaw-only
    position = np.array(episode.start_position, np.float64)
    for action in [a for chunk in SCRIPT for a in chunk]:
        if action == 1:
            position += 0.25 * np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])
        elif action in (2, 3):
            yaw += math.radians(15.0 if action == 2 else -15.0)
    return position, yaw


def test_adapter_configures_habitat_as_streamvln_does():
    episodes = first_episodes(2)
    sim = make_adapter(episodes)
    hab = sim.env._config.habitat
    assert (hab.simulator.turn_angle, hab.simulator.forward_step_size, hab.environment.max_episode_steps) == \
        (15, 0.25, 500)
    for name in ("rgb_sensor", "depth_sensor"):
        sensor = hab.simulator.agents.main_agent.sim_sensors[name]
        assert (sensor.height, sensor.width, sensor.hfov, list(sensor.position)) == (480, 640, 79.0, [0, 1.25, 0])
    assert hab.task.measurements.success.success_distance == 3.0
    assert hab.environment.iterator_options.shuffle is False
    with pytest.raises(AttributeError, match="read-only"):
        hab.simulator.turn_angle = 30  # outside read_write, as omegaconf
    sim.close()


def test_episodes_run_stop_ends_them_and_metrics_equal_habitats_measures(server):
    episodes = first_episodes(3)
    sim = make_adapter(episodes)
    with PolicyClient(server.url, timeout=10) as client:
        for episode in episodes:
            record = worker.run_episode(client, sim, episode)
            assert record["actions"] == [a for chunk in SCRIPT for a in chunk]  # STOP ended it
            assert record["steps"] == 9 and sim.env.episode_over
            end, yaw = expected_end(episode)
            state = sim.env.sim.get_agent_state()
            np.testing.assert_allclose(state.position, end, atol=1e-4)
            habitat_metrics = sim.env.get_metrics()
            for key in ("distance_to_goal", "success", "spl"):
                assert record["metrics"][key] == pytest.approx(habitat_metrics[key], abs=1e-5), key
            assert record["metrics"]["path_length"] == pytest.approx(0.25 * FORWARDS_BEFORE_STOP, abs=1e-4)
            assert not math.isnan(record["metrics"]["ndtw"])  # the _gt file beside the split was found
    sim.close()
    opens = [m for m in server.received if m["type"] == "open"]
    assert len(opens) == 1 and opens[0]["image_size"] == [480, 640]
    np.testing.assert_allclose(protocol.decode_intrinsics(opens[0]["intrinsics"]), pinhole(480, 640, 79.0))
    steps = [m for m in server.received if m["type"] == "step"]
    first_pose = protocol.decode_pose(steps[0]["pose"])  # camera 1.25 m above the start, OpenCV axes
    np.testing.assert_allclose(first_pose[:3, 3], np.add(episodes[0].start_position, [0, 1.25, 0]), atol=1e-5)
    depth = protocol.decode_depth(steps[0]["depth"])  # uint16 mm; the floor 1.25 m below, the sky at max_depth
    focal = pinhole(480, 640, 79.0)[0, 0]
    assert depth.shape == (480, 640) and abs(int(depth[-1, 320]) - 1250 * focal / 239.5) <= 1
    assert (depth[:240] == 10000).all()


def test_failures_are_recorded_the_rank_goes_on_and_reruns_never_crash(server, tmp_path, capsys):
    out = str(tmp_path / "out")
    episodes = first_episodes(3)
    server.fail_text = episodes[1].instruction
    assert worker.main(args_for(out, server.url, "--max-episodes", "3")) == 0
    records = worker.read_results(out)
    assert [r["episode_id"] for r in records] == [e.episode_id for e in episodes]
    assert records[1]["metrics"] is None and "ServerError" in records[1]["error"] and "scripted failure" in \
        records[1]["error"]
    assert records[0]["metrics"] and records[2]["metrics"]  # the episode after the failure ran
    err = capsys.readouterr().err
    assert err.count("[rank 0] ") == 4 and "2/3 episode" in err and "FAILED" in err  # a line per episode
    # A rerun of the finished rank: nothing to do, no crash; --retry-failed runs only the failed one.
    assert worker.main(args_for(out, server.url, "--max-episodes", "3")) == 0
    assert len(worker.read_results(out)) == 3
    assert "0 to run" in capsys.readouterr().err
    server.fail_text = None
    assert worker.main(args_for(out, server.url, "--max-episodes", "3", "--retry-failed")) == 0
    assert len(worker.read_results(out)) == 4
    summary = worker.merge_results(out)
    assert summary["episodes"] == 3 and "failed_episodes" not in summary
    merged = worker.read_results(out)
    assert [r["episode_id"] for r in merged] == [e.episode_id for e in episodes] and not any(
        r.get("error") for r in merged)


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


def run_worker_subprocess(out, url, *extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([FAKE_HABITAT, os.path.dirname(HERE)]))
    return subprocess.Popen([sys.executable, "-m", "streamvln_jax.client.habitat_worker",
                             *args_for(out, url, "--quiet", *extra)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_a_killed_worker_resumes_without_repeating_or_losing_an_episode(tmp_path):
    server = ScriptedServer(delay=0.05)  # ~0.15 s per episode: the kill lands mid-run
    out = str(tmp_path / "out")
    path = os.path.join(out, worker.RESULTS)
    try:
        process = run_worker_subprocess(out, server.url, "--max-episodes", "8")
        deadline = time.time() + 120
        while time.time() < deadline and process.poll() is None:
            if os.path.isfile(path) and open(path).read().count("\n") >= 2:
                break
            time.sleep(0.01)
        assert process.poll() is None, process.communicate()
        process.send_signal(signal.SIGKILL)
        process.wait()
        killed_with = [r["episode_id"] for r in worker.read_results(out)]
        assert 2 <= len(killed_with) < 8
        process = run_worker_subprocess(out, server.url, "--max-episodes", "8")
        stdout, stderr = process.communicate(timeout=120)
        assert process.returncode == 0, stderr
    finally:
        server.close()
    ids = [r["episode_id"] for r in worker.read_results(out)]
    assert ids[: len(killed_with)] == killed_with  # the rerun appended, kept what was there
    assert sorted(ids) == sorted(e.episode_id for e in first_episodes(8))  # none lost, none twice
    assert all(r["steps"] == 9 for r in worker.read_results(out))
    assert worker.merge_results(out)["episodes"] == 8  # the killed worker's lock is not held any more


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


def test_the_test_split_loads_without_goals_and_runs_to_a_leaderboard_submission(server, tmp_path):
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
            "--server", server.url, "--out", out, "--reconnect", "0", "--quiet"]
    assert worker.main(args) == 0
    records = worker.read_results(out)
    assert [r["metrics"] for r in records] == [None] * 3
    submission = json.load(open(os.path.join(out, SUBMISSION)))
    assert sorted(submission) == sorted(e.episode_id for e in episodes)
    for episode in episodes:
        entries = submission[episode.episode_id]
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
    with pytest.raises(SystemExit, match="has no 'goals'.*cannot be computed"):
        gridworld_worker.main(args[:-1] + ["--sim", "gridworld", "--scenes", str(tmp_path)])


def test_heading_is_the_left_positive_yaw_from_minus_z():
    for yaw in np.linspace(-3.1, 3.1, 13):
        quat = [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]
        assert heading(quat) == pytest.approx(yaw, abs=1e-9)
        assert heading([-q for q in quat]) == pytest.approx(yaw, abs=1e-9)  # q and -q are one rotation


def test_a_lost_connection_reconnects_and_resumes(server, tmp_path, capsys):
    out = str(tmp_path / "out")
    server.drop_at_step = 5  # in the second episode (3 model calls per episode)
    assert worker.main(args_for(out, server.url, "--max-episodes", "3", "--reconnect", "1", "--reconnect-wait",
                                "0")) == 0
    assert "lost the server" in capsys.readouterr().err
    records = worker.read_results(out)
    assert [r["episode_id"] for r in records] == [e.episode_id for e in first_episodes(3)]  # none twice
    assert all(r["steps"] == 9 and not r.get("error") for r in records)
    server.close()
    with pytest.raises(SystemExit, match="unreachable.*rerun the same command to resume"):
        worker.main(args_for(str(tmp_path / "other"), server.url, "--max-episodes", "1"))


def test_a_rerun_by_another_producer_is_refused_and_overwrite_moves_the_old_results_aside(server, tmp_path,
                                                                                         capsys):
    out = str(tmp_path / "out")
    assert worker.main(args_for(out, server.url, "--max-episodes", "1")) == 0
    with pytest.raises(SystemExit, match=r"holds the results of another run \(policy scripted\); this run differs "
                                         r"in settings\.max_steps \(None there, 5 now\)"):
        worker.main(args_for(out, server.url, "--max-episodes", "2", "--max-steps", "5"))
    assert len(worker.read_results(out)) == 1  # nothing written by the refused run
    assert worker.main(args_for(out, server.url, "--max-episodes", "1", "--max-steps", "5", "--overwrite")) == 0
    with open(os.path.join(str(tmp_path), "out.old-1", "provenance.json")) as f:
        assert json.load(f)["producer"]["settings"]["max_steps"] is None  # the old results, moved aside whole
    assert len(worker.read_results(os.path.join(str(tmp_path), "out.old-1"))) == 1
    summary = worker.merge_results(out)
    with open(os.path.join(out, worker.SUMMARY)) as f:
        assert json.load(f) == summary  # strict JSON: an undefined mean is null
    assert summary["producer"]["policy"] == "scripted" and summary["producer"]["settings"]["max_steps"] == 5
    assert summary["episodes"] == 1 and summary["undefined_values"] == 0
