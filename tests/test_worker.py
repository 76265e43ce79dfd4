"""The Habitat worker's loop, driven over GridWorld-CE through the policy server, gives the records of the eval
runner's imperative loop over the same agent in-process; it resumes; it shards like the official eval; it stays
JAX-free and Python 3.9 compatible."""

import ast
import dataclasses
import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest

from streamvln_jax.errors import UserError

from streamvln_jax.client import habitat_worker as worker
from streamvln_jax.config import load_config
from streamvln_jax.vlnce.episodes import load_episodes
from streamvln_jax.eval.policies import play_actions
from streamvln_jax.eval.runner import public_record, run_imperative
from streamvln_jax.serve.cli import load_agent
from streamvln_jax.serve.server import BackgroundServer, PolicyServer
from streamvln_jax.sim import GridEnv, core, geometry
from streamvln_jax.sim import worker as gridworld_worker
from streamvln_jax.sim.episodes_gen import make_dataset
from streamvln_jax.testing import write_tiny_checkpoint
from test_serve import SERVED_MODEL

CFG = load_config("configs/tiny.yaml")
SIM_OVERRIDES = ["sim.max_steps=12"]  # 3 turns an episode: never_stop runs every episode to the limit


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("gridworld"))
    make_dataset(root, 2, 2, 0, 0.5)
    return root


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    checkpoint = write_tiny_checkpoint(str(tmp_path_factory.mktemp("ckpt")), SERVED_MODEL, never_stop=True)
    return load_agent(checkpoint, "configs/tiny.yaml", [], 16)  # B = 16 as in test_serve: one compile


def worker_args(dataset, out, *extra):
    return ["--episodes", os.path.join(dataset, "episodes", "{split}", "{split}.json.gz"), "--split", "val_unseen",
            "--sim", "gridworld", "--scenes", os.path.join(dataset, "scenes"), "--sim-config",
            "configs/sim/tiny.yaml", *SIM_OVERRIDES, "--out", out, "--no-progress",
            "--timeout", "600", *extra]  # the first step compiles the server's batch: over 120 s on a loaded machine


class RowZeroPolicy:
    """The in-process agent for run_imperative: one episode in row 0 of a batch-16 state, its turn's actions played."""

    def __init__(self, agent):
        self.agent = agent
        self.state = None

    def begin(self, env, episode, seed):
        self.state = self.agent.reset_row(self.agent.initial_state(), 0, episode.instruction)

    def play_turn(self, env, obs, turn):
        rgb = np.zeros((self.agent.batch_size, *obs["rgb"].shape), np.uint8)
        rgb[0] = obs["rgb"]
        self.state, actions = self.agent.act(self.state, rgb, rows=np.arange(self.agent.batch_size) == 0)
        return play_actions(env, obs, actions[0])

    def stats(self):
        return {}


def reference_records(agent, dataset):
    episodes = load_episodes(os.path.join(dataset, "episodes", "val_unseen", "val_unseen.json.gz"))
    params = core.EnvParams.from_config(load_config("configs/sim/tiny.yaml", SIM_OVERRIDES).sim)
    env = GridEnv(episodes, os.path.join(dataset, "scenes"), params)
    mine = worker.shard_episodes(episodes, 0, 1)
    return [public_record(r) for r in run_imperative(env, RowZeroPolicy(agent), mine)]


def assert_same_records(got, expected):
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        assert (g["scene_id"], g["episode_id"], g["steps"], g["actions"]) == \
            (e["scene_id"], e["episode_id"], e["steps"], e["actions"])
        assert g["metrics"].keys() == e["metrics"].keys()
        np.testing.assert_allclose([g["metrics"][k] for k in e["metrics"]], [e["metrics"][k] for k in e["metrics"]],
                                   rtol=0, atol=1e-9)


def test_worker_through_the_server_matches_the_in_process_runner_and_resumes(agent, dataset, tmp_path):
    out = str(tmp_path / "results")
    with BackgroundServer(PolicyServer(agent, "tiny")) as server:
        assert gridworld_worker.main(worker_args(dataset, out, "--server", server.url)) == 0
        first = worker.read_results(out)
        expected = reference_records(agent, dataset)
        assert_same_records(first, expected)
        assert all(not np.isnan(r["metrics"]["ndtw"]) for r in first)  # the _gt file was found
        # A rerun has nothing left to do; a kill mid-line is repaired and only the cut episode runs again.
        assert gridworld_worker.main(worker_args(dataset, out, "--server", server.url)) == 0
        assert worker.read_results(out) == first
        path = os.path.join(out, worker.RESULTS)
        lines = open(path).read().splitlines(keepends=True)
        with open(path, "w") as f:
            f.writelines(lines[:-1] + [lines[-1][:20]])
        assert gridworld_worker.main(worker_args(dataset, out, "--server", server.url)) == 0
        assert_same_records(worker.read_results(out), expected)
        assert server.server.sessions.in_use == 0


def test_ranks_split_the_episodes_and_merge(agent, dataset, tmp_path):
    out = str(tmp_path / "results")
    with BackgroundServer(PolicyServer(agent, "tiny")) as server:
        for rank in range(2):
            gridworld_worker.main(worker_args(dataset, out, "--server", server.url, "--rank", str(rank), "--world-size", "2",
                                    "--limit", "2"))  # the ranks share the first 2
    assert sorted(os.listdir(out)) == ["provenance.json", "results.rank0.jsonl", "results.rank1.jsonl"]
    summary = worker.merge_results(out)
    assert sorted(os.listdir(out)) == ["provenance.json", "results.jsonl", "summary.json"]
    assert summary["episodes"] == 2 and summary["producer"]["policy"] == "tiny"  # the server's info reply
    assert json.load(open(os.path.join(out, "summary.json")))["episodes"] == 2


def test_shard_episodes_takes_every_world_size_th_episode_of_each_sorted_scene():
    episodes = [types.SimpleNamespace(scene_id=s, episode_id=str(i)) for i, s in enumerate("bacbcaabb")]
    for world in (1, 2, 3):
        shards = [worker.shard_episodes(episodes, r, world) for r in range(world)]
        assert sorted(e.episode_id for s in shards for e in s) == sorted(e.episode_id for e in episodes)
        for rank, shard in enumerate(shards):
            for scene in "abc":
                of_scene = [e for e in episodes if e.scene_id == scene]
                assert [e for e in shard if e.scene_id == scene] == \
                    [e for i, e in enumerate(of_scene) if i % world == rank]
            assert [e.scene_id for e in shard] == sorted(e.scene_id for e in shard)
    with pytest.raises(UserError, match="--rank 2 must be in"):
        worker.shard_episodes(episodes, 2, 2)


def test_camera_pose_matches_the_simulators_camera_to_world():
    for yaw in np.linspace(-3.0, 3.0, 7):
        position = np.array([1.5, 0.1, -2.0])
        expected = np.asarray(geometry.camera_to_world(position, yaw, 1.25))
        quat = np.asarray(geometry.yaw_to_quaternion(yaw))
        np.testing.assert_allclose(worker.camera_to_world(position, quat, 1.25), expected, atol=1e-5)


def test_worker_imports_no_jax_and_parses_as_python_3_9():
    code = ("import sys; import streamvln_jax.client.habitat_worker, streamvln_jax.client.policy_client; "
            "import streamvln_jax.vlnce.metrics, streamvln_jax.vlnce.episodes; "
            "bad = [m for m in ('jax', 'habitat', 'torch', 'transformers') if m in sys.modules]; "
            "sys.exit(1 if bad else 0)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
    for module in (worker, sys.modules["streamvln_jax.client.policy_client"],
                   sys.modules["streamvln_jax.client.protocol"], sys.modules["streamvln_jax.vlnce.results"],
                   sys.modules["streamvln_jax.vlnce.metrics"], sys.modules["streamvln_jax.vlnce.episodes"]):
        ast.parse(open(module.__file__).read(), feature_version=(3, 9))


REAL_VAL_SEEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "real",
                             "r2r_vlnce_v1-3", "val_seen")


def test_habitat_adapter_through_the_real_server_on_real_r2r_episodes(agent, monkeypatch, tmp_path):
    """The real HabitatAdapter (over tests/fake_habitat) and the real server: actions applied as habitat
    applies them, our metrics equal habitat's measures, the worker's main writes the same record; an instruction
    over agent.max_instruction_tokens is cut, flagged in its results line, never refused."""
    if not os.path.isdir(REAL_VAL_SEEN):
        pytest.skip(f"the real R2R-CE val_seen split is not at {REAL_VAL_SEEN} (see shared/real/README.md)")
    monkeypatch.syspath_prepend(os.path.join(os.path.dirname(os.path.abspath(__file__)), "fake_habitat"))
    path = os.path.join(REAL_VAL_SEEN, "val_seen.json.gz")
    episodes = load_episodes(path)[:2]  # the file's first two (`--limit 1` runs the first)
    sim = worker.HabitatAdapter(episodes, path, "val_seen", None, None, "R2RVLN-v1", True, max_steps=24)
    from streamvln_jax.client.policy_client import PolicyClient

    records = []
    with BackgroundServer(PolicyServer(agent, "tiny")) as server, PolicyClient(server.url, timeout=300) as client:
        for episode in episodes:
            record = worker.run_episode(client, sim, episode)
            records.append(record)
            assert record["steps"] == 24 and set(record["actions"]) <= {1, 2, 3}  # never_stop: the step limit
            start = np.asarray(episode.start_position)
            end = np.asarray(sim.env.sim.get_agent_state().position, np.float64)
            forwards = record["actions"].count(1)
            assert record["metrics"]["path_length"] == pytest.approx(0.25 * forwards, abs=1e-4)
            assert np.linalg.norm(end - start) <= 0.25 * forwards + 1e-4
            measures = sim.env.get_metrics()
            for key in ("distance_to_goal", "success", "spl"):
                assert record["metrics"][key] == pytest.approx(measures[key], abs=1e-5), key
            assert record["metrics"]["success"] == 0.0  # no STOP, no success
        # The worker's main end to end (fake habitat, this server) gives the same record (its resume after a
        # kill: the first test here with this server, test_worker_habitat with a SIGKILL).
        out = str(tmp_path / "results")
        assert worker.main(["--episodes", os.path.join(REAL_VAL_SEEN, "{split}.json.gz"), "--split", "val_seen",
                            "--server", server.url, "--out", out, "--limit", "1", "--max-steps", "24",
                            "--reconnect", "0", "--no-progress"]) == 0
        assert_same_records(worker.read_results(out), records[:1])
        long_text = " ".join(["walk past the red sofa and stop at the door."] * 60)  # ~600 words
        short = worker.HabitatAdapter(episodes[:1], path, "val_seen", None, None, "R2RVLN-v1", True, max_steps=4)
        record = worker.run_episode(client, short, dataclasses.replace(episodes[0], instruction=long_text))
        short.close()
        assert client.instruction_truncated and record["steps"] == 4
        assert record["instruction_truncated"] and "instruction_truncated" not in records[0]  # the results line
        client.reset(episodes[0].instruction)
        cut, truncated = agent.fit_instruction(episodes[0].instruction)
        assert client.instruction_truncated == truncated
    sim.close()
