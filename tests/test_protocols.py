"""The seams of the jitted evaluation (streamvln_jax.protocols): a second simulator and a fourth policy, written
here against the `Simulator` and `Policy` protocols alone, run through `eval` (`runner.run_eval` with refill, the
CLI with --sim and the fixed scan), and every record equals a plain Python replay of the corridor; an unknown
--sim is a one-line error naming the registered simulators."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from streamvln_jax import cli
from streamvln_jax.eval import policies, runner, simulators
from streamvln_jax.eval.runner import EvalOptions, PolicyBundle
from streamvln_jax.protocols import PrefillTokens, TurnInputs
from streamvln_jax.vlnce.episodes import Episode, write_r2r
from streamvln_jax.vlnce.metrics import METRIC_KEYS, episode_metrics

STEP = 0.5  # metres a FORWARD moves along the corridor
MAX_STEPS = 12
SUCCESS = 0.75  # sim.success_distance of these runs
METRIC_TOL = 1e-5  # float32 in-graph metrics vs float64 NumPy


# ------------------------------------------------------------------------------------------- the corridor


@dataclasses.dataclass(frozen=True)
class CorridorParams:
    max_steps: int
    success_distance: float
    size: int  # frames are size x size


class CorridorState(NamedTuple):
    position: jax.Array  # f32 [3]: x along the corridor
    steps: jax.Array
    stopped: jax.Array
    done: jax.Array


class CorridorEpisode(NamedTuple):
    start_position: jax.Array
    goal: jax.Array
    gt_locations: jax.Array  # [8, 3]
    gt_mask: jax.Array


class CorridorScenes:
    """<scenes_dir>/<scene_id>.json holds {"length": metres}; FORWARD stops at the far wall."""

    def __init__(self, scenes_dir, scene_ids):
        self.lengths = {}
        for sid in set(scene_ids):
            with open(os.path.join(scenes_dir, f"{sid}.json"), encoding="utf-8") as f:
                self.lengths[sid] = json.load(f)["length"]

    def __getitem__(self, scene_id):
        return {"length": np.float32(self.lengths[scene_id])}

    def episode_arrays(self, episode):
        gt = np.zeros((8, 3), np.float32)
        gt[: len(episode.gt_locations)] = episode.gt_locations
        return CorridorEpisode(np.asarray(episode.start_position, np.float32),
                               np.asarray(episode.goal_position, np.float32), gt,
                               np.arange(8) < len(episode.gt_locations))


@dataclasses.dataclass(frozen=True)
class Corridor:
    """A straight corridor along x: FORWARD moves STEP toward the far wall, LEFT and RIGHT only take a step."""

    def params_from_config(self, config, render_size=None):
        return CorridorParams(config.sim.max_steps, config.sim.success_distance, render_size or 4)

    def scene_store(self, sim_params, scenes_dir, scene_ids):
        return CorridorScenes(scenes_dir, scene_ids)

    def reset(self, sim_params, scene, episode):
        return CorridorState(jnp.asarray(episode.start_position, jnp.float32), jnp.int32(0), jnp.array(False),
                             jnp.array(False))

    def step(self, sim_params, scene, episode, state, action):
        x = jnp.minimum(state.position[0] + jnp.where(action == 1, STEP, 0.0), scene["length"])
        steps = state.steps + 1
        moved = CorridorState(state.position.at[0].set(x), steps, action == 0,
                              (action == 0) | (steps >= sim_params.max_steps))
        return jax.tree.map(lambda new, old: jnp.where(state.done, old, new), moved, state)

    def render(self, sim_params, scene, state):
        s = sim_params.size
        return jnp.zeros((s, s, 3), jnp.uint8), jnp.ones((s, s, 1), jnp.float32)

    def observation_spec(self, sim_params):
        s = sim_params.size
        return {"rgb": jax.ShapeDtypeStruct((s, s, 3), jnp.uint8),
                "depth": jax.ShapeDtypeStruct((s, s, 1), jnp.float32)}

    def distance_to_goal(self, scene, episode, position):
        return jnp.abs(episode.goal[0] - position[0])

    def camera_pose(self, sim_params, state):
        return jnp.eye(4, dtype=jnp.float32).at[:3, 3].set(state.position)

    def intrinsics(self, sim_params):
        return jnp.eye(4, dtype=jnp.float32)

    def top_down(self, scene, episode, states):
        return None  # no map: an episode video is its frames


# ------------------------------------------------------------------------------------------- the fourth policy


@dataclasses.dataclass(frozen=True)
class WalkN:
    """FORWARD as many times as the instruction's first word says, then STOP."""

    actions_per_turn: int = 4
    needs_rgb = False
    needs_depth = False
    waits = False

    def episode_starts(self, episodes, seeds):
        return np.array([int(e.instruction.split()[0]) for e in episodes], np.int32)

    def initial_state(self, episodes, seeds, instructions):
        return jnp.asarray([int(text.split()[0]) for text in instructions], jnp.int32)

    def reset_rows(self, state, rows, starts, episodes):
        return jnp.where(rows, starts, state)

    def turn(self, policy_params, state, inputs: TurnInputs):
        k = jnp.arange(self.actions_per_turn)[None, :]
        left = state[:, None]
        actions = jnp.where(k < left, 1, jnp.where(k == left, 0, -1)).astype(jnp.int32)
        return jnp.maximum(state - self.actions_per_turn, -1), actions

    def stats(self, state):
        return {}

    def prefill_tokens(self, state):
        return PrefillTokens.zeros()


# ------------------------------------------------------------------------------------------- the plain replay


def replay(episode, actions, length):
    """Positions and NumPy metrics of `actions` in the corridor, one step at a time."""
    x = episode.start_position[0]
    positions = [list(episode.start_position)]
    for action in actions:
        x = min(x + STEP, length) if action == 1 else x
        positions.append([x, 0.0, 0.0])
    geodesic = [abs(episode.goal_position[0] - p[0]) for p in positions]
    return episode_metrics(positions, geodesic, bool(actions) and actions[-1] == 0, episode.gt_locations, SUCCESS)


def corridor_episodes():
    """(episodes, corridor lengths): starts, goals and walk lengths that end at, short of, past and at the
    wall of the goal, and one that never stops (the step limit)."""
    lengths = {"hall": 3.0, "alley": 6.0}
    spec = [("hall", 0.0, 2.0, 4), ("hall", 0.5, 2.5, 9), ("alley", 1.0, 5.0, 3), ("alley", 0.0, 1.0, 2),
            ("hall", 1.0, 3.0, 20)]
    episodes = []
    for i, (scene, start, goal, n) in enumerate(spec):
        gt = [[x, 0.0, 0.0] for x in np.linspace(start, goal, 4)]
        episodes.append(Episode(episode_id=str(i + 1), trajectory_id=str(i + 1), scene_id=scene,
                                start_position=[start, 0.0, 0.0], start_rotation=[0.0, 0.0, 0.0, 1.0],
                                goal_position=[goal, 0.0, 0.0], goal_radius=SUCCESS, reference_path=gt,
                                instruction=f"{n} steps forward", gt_locations=gt, geodesic_distance=goal - start))
    return episodes, lengths


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("corridor")
    episodes, lengths = corridor_episodes()
    os.makedirs(root / "scenes")
    for sid, length in lengths.items():
        (root / "scenes" / f"{sid}.json").write_text(json.dumps({"length": length}))
    path, _ = write_r2r(str(root / "episodes"), "val", episodes, ["steps", "forward"])
    simulators.register_simulator("corridor", Corridor())
    return episodes, lengths, path, str(root / "scenes")


def overrides():
    return [f"sim.max_steps={MAX_STEPS}", f"sim.success_distance={SUCCESS}"]


def read_records(out):
    with open(os.path.join(out, "results.jsonl"), encoding="utf-8") as f:
        return {r["episode_id"]: r for r in map(json.loads, f)}


def assert_metrics(record, want):
    for key in METRIC_KEYS:
        np.testing.assert_allclose(record["metrics"][key], want[key], rtol=METRIC_TOL, atol=METRIC_TOL,
                                   err_msg=f"episode {record['episode_id']} {key}")


def test_a_fourth_policy_on_a_second_simulator_through_run_eval(dataset, tmp_path):
    """Batch 2 over 5 episodes with refill: rows pull the next episode as theirs end (WalkN.reset_rows)."""
    from streamvln_jax.config import load_config

    episodes, lengths, _, scenes = dataset
    config = load_config("configs/tiny.yaml", overrides())
    bundle = PolicyBundle("walk-n", WalkN(), None, config, make_imperative=None)
    out = str(tmp_path / "out")
    summary = runner.run_eval(bundle, episodes, scenes, EvalOptions(out, batch_size=2, progress=False,
                                                                      sim="corridor"))
    records = read_records(out)
    assert sorted(records) == [e.episode_id for e in episodes] and summary["episodes"] == 5
    for episode in episodes:
        n = int(episode.instruction.split()[0])
        want_actions = ([1] * n + [0])[:MAX_STEPS]
        record = records[episode.episode_id]
        assert record["actions"] == want_actions and record["steps"] == len(want_actions)
        assert_metrics(record, replay(episode, want_actions, lengths[episode.scene_id]))
    # the walks end at the goal; 0.5 m past it, held by the wall; 2.5 m short; at it; at it without a STOP
    assert [records[e.episode_id]["metrics"]["success"] for e in episodes] == [1, 1, 0, 1, 0]


def test_eval_cli_selects_the_simulator_by_name(dataset, tmp_path, capsys):
    """`eval --sim corridor --policy random --no-refill` (the fixed scan): the random policy's draws
    (policies.random_actions per turn, from the per-episode seed) replayed in the corridor give each record's
    actions and metrics."""
    episodes, lengths, path, scenes = dataset
    out = str(tmp_path / "random")
    code = cli.main(["eval", "--sim", "corridor", "--policy", "random", "--episodes", path, "--scenes", scenes,
                     "--out", out, "--batch", "2", "--seed", "3", "--no-refill", "--no-progress", "--video", "1",
                     *overrides()])
    assert code == 0
    records = read_records(out)
    (video,) = os.listdir(os.path.join(out, "videos"))
    with Image.open(os.path.join(out, "videos", video)) as gif:
        assert gif.size == (4, 4)  # the corridor's 4x4 frames alone, no map panel: it has none
    assert sorted(records) == [e.episode_id for e in episodes]
    for episode in episodes:
        seed = policies.episode_seed(3, episode.scene_id, episode.episode_id)
        actions, turn = [], 0
        while len(actions) < MAX_STEPS and 0 not in actions:
            drawn = np.asarray(policies.random_actions(jnp.uint32(seed), jnp.int32(turn)))
            actions += [int(a) for a in drawn if a >= 0][: MAX_STEPS - len(actions)]
            turn += 1
        record = records[episode.episode_id]
        assert record["actions"] == actions
        assert_metrics(record, replay(episode, actions, lengths[episode.scene_id]))
    with open(os.path.join(out, "provenance.json"), encoding="utf-8") as f:
        assert json.load(f)["producer"]["sim"] == "corridor"  # never resumed as a GridWorld-CE folder

    assert cli.main(["eval", "--sim", "habitat", "--policy", "random", "--episodes", path, "--scenes", scenes,
                     "--out", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --sim habitat: not a registered simulator (registered: corridor, gridworld)"
    assert not os.path.exists(tmp_path / "no")
