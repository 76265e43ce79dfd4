"""GridWorld-CE's agent radius and depth range (docs/simulator.md, "Agent radius and depth range"): a 0.18 m agent
cannot pass a gap a 0.1 m agent passes, and the oracle plans around it; depth clipped to [0.5, 5] m and normalised
as a plain computation on a rendered frame says; the RxR-Habitat preset through the `eval` subcommand's entry."""

import json
import math
import os

import jax
import numpy as np
import pytest

from eval_helpers import assert_ran_to_the_end
from streamvln_jax.agent.pruning import valid_depth
from streamvln_jax.cli import main as cli_main
from streamvln_jax.config import ConfigError, load_config
from streamvln_jax.sim import core, scene as scene_lib
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.vlnce.episodes import Episode, write_rxr
from test_sim_core import _brute_depth as brute_depth

PRESET = os.path.join(os.path.dirname(__file__), os.pardir, "configs", "sim", "rxr_habitat.yaml")
SCENE_ID = "gridworld/gap/gap.npz"
# A 6 x 7 m room split at z 3.0-3.2 m by a wall with a 0.35 m gap (x 0.5-0.85 m) and a 1 m door (x 4.5-5.5 m):
# the gap is wider than a 0.1 m agent (0.2 m) and narrower than a 0.18 m one (0.36 m).
WALL_Z, GAP_X, DOOR_X = (60, 64), (10, 17), (90, 110)
RES = scene_lib.RESOLUTION


def gap_scene():
    height = np.zeros((120, 140), np.float32)
    height[:2], height[-2:], height[:, :2], height[:, -2:] = 3.0, 3.0, 3.0, 3.0
    height[:, WALL_Z[0]:WALL_Z[1]] = 3.0
    for x0, x1 in (GAP_X, DOOR_X):
        height[x0:x1, WALL_Z[0]:WALL_Z[1]] = 0.0
    material = np.where(height > 0, scene_lib.FIRST_WALL, 0).astype(np.int32)
    none = np.full(height.shape, -1, np.int32)
    return scene_lib._assemble(np.random.default_rng(0), height, material, none, none, [], [], 3.0, 0.0,
                               np.zeros(2, np.float32), 0)


def episode(start_xz, goal_xz, yaw=math.pi):
    """yaw pi faces +z (the identity faces -z)."""
    start, goal = [start_xz[0], 0.0, start_xz[1]], [goal_xz[0], 0.0, goal_xz[1]]
    return Episode(episode_id="1", trajectory_id="1", scene_id=SCENE_ID, start_position=start,
                   start_rotation=[0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)], goal_position=goal,
                   goal_radius=3.0, reference_path=[start, goal], instruction="go through the wall",
                   gt_locations=[start, goal], language="en-US", role="guide", instruction_id="1")


def clearance(scene, xz):
    """Distance (m) from each point [N, 2] to the nearest occupied cell (a 5 cm square), by brute force."""
    occupied = np.argwhere(np.asarray(scene.height) > scene_lib.MAX_CLIMB)
    lo = occupied * RES + np.asarray(scene.origin)
    gap = np.maximum(np.maximum(lo[None] - xz[:, None], xz[:, None] - (lo[None] + RES)), 0.0)
    return np.sqrt((gap**2).sum(-1)).min(1)


@pytest.fixture(scope="module")
def scene():
    return gap_scene()


@pytest.fixture(scope="module")
def envs(scene):
    """GridEnv under the preset (no rendering), for a 0.1 m and a 0.18 m agent (the radius is data to the jitted
    step, so both run one program)."""
    preset = load_config(PRESET).sim
    return {r: GridEnv([], {SCENE_ID: scene}, core.EnvParams.from_config(preset, render=False, agent_radius=r))
            for r in (0.1, 0.18)}


GAP_MIDDLE = (GAP_X[0] + GAP_X[1]) / 2 * RES
START, GOAL = [GAP_MIDDLE, 1.5], [GAP_MIDDLE, 4.5]  # 3 m apart straight through the gap


@pytest.mark.parametrize("radius", [0.1, 0.18])
def test_a_wide_agent_cannot_pass_the_gap_and_the_oracle_goes_round(scene, envs, radius):
    env = envs[radius]
    env.reset(episode([GAP_MIDDLE, 2.5], GOAL))
    for _ in range(8):  # 2 m straight at the gap's middle: through the wall band (z 3.0-3.2 m) unless blocked
        env.step(core.FORWARD)
    z = float(env.agent_pose()[0][2])
    if radius == 0.1:
        assert z == pytest.approx(4.5, abs=1e-4) and not env.previous_step_collided
    else:
        assert z < WALL_Z[0] * RES and env.previous_step_collided  # stopped at the gap's mouth

    env.reset(episode(START, GOAL))
    xz = [env.agent_pose()[0][[0, 2]]]
    while not env.episode_over:
        env.step(env.oracle_action())
        xz.append(env.agent_pose()[0][[0, 2]])
    xz = np.asarray(xz)
    metrics = env.get_metrics()
    assert metrics["success"] == 1.0 and metrics["distance_to_goal"] < 0.25
    a, b = xz[:-1], xz[1:]  # the steps that overlap the wall band in z: both their ends in the gap's / door's x span
    crossing = (np.maximum(a[:, 1], b[:, 1]) > WALL_Z[0] * RES) & (np.minimum(a[:, 1], b[:, 1]) < WALL_Z[1] * RES)
    x = np.r_[a[crossing, 0], b[crossing, 0]]
    through = GAP_X if radius == 0.1 else DOOR_X
    assert len(x) and np.all((x > through[0] * RES) & (x < through[1] * RES)), x
    if radius == 0.1:
        assert metrics["path_length"] < 3.3  # straight through the gap
    else:
        assert metrics["path_length"] > 8.0  # round by the door
        # 4 whole cells of erosion keep every pose this clear of the walls (a cell's diagonal short of 0.18 m)
        assert clearance(scene, xz).min() >= 0.15


def test_depth_is_clipped_and_normalised_over_min_and_max_depth(scene):
    preset = load_config(PRESET).sim
    assert (preset.min_depth, preset.max_depth) == (0.5, 5.0)
    params = core.EnvParams.from_config(preset, height=48, width=64)
    # 0.2 m from the dividing wall, turned 17 degrees toward it from looking along it: the wall within 0.5 m on
    # the right, the room's far end and the view through the gap beyond 5 m
    position, yaw = np.array([0.3, 0.0, WALL_Z[0] * RES - 0.2], np.float32), -math.pi / 2 - 0.3
    arrays = core.to_device(core.episode_arrays(scene, episode(position[[0, 2]], GOAL, yaw)))
    _, obs = jax.jit(core.reset, static_argnums=0)(params, core.to_device(scene), arrays)
    observed = np.asarray(obs["depth"])[..., 0]
    metres = brute_depth(core.EnvParams.from_config(params, min_depth=0.0, max_depth=10.0), scene, position, yaw)
    near, far = metres < 0.49, metres > 5.01
    assert near.mean() > 0.05 and far.mean() > 0.05  # both clips matter in this frame
    plain = (np.clip(metres, 0.5, 5.0) - 0.5) / (5.0 - 0.5)
    # the ray march's 2 mm step (0.00045 normalised); a few pixels may graze a box edge differently
    assert np.mean(np.abs(observed - plain) < 1e-3) > 0.99
    assert np.mean(observed[near] == 0.0) > 0.99 and np.mean(observed[far] == 1.0) > 0.99
    depth = core.depth_metres(params, observed)  # what the agent prunes with (eval.policies, collect, the worker)
    np.testing.assert_allclose(depth, 0.5 + 4.5 * observed, atol=1e-6)
    assert np.asarray(valid_depth(depth, preset.max_depth, preset.min_depth)).tolist() == \
        ((depth > 0.5) & (depth < 5.0)).tolist()  # both clip values are no surface
    with pytest.raises(ConfigError, match=r"sim.min_depth \(5.0\) and sim.max_depth \(5.0\)"):
        load_config(PRESET, ["sim.min_depth=5.0"])


def test_the_rxr_habitat_preset_runs_through_eval(scene, tmp_path):
    """A few steps of the random policy (the cheapest program) under the preset, through `streamvln-jax eval`:
    its scenes are navigable for 0.18 m, so the goal behind the gap is the detour by the door away."""
    scene_lib.save_scene(tmp_path / "scenes" / SCENE_ID, scene)
    path, _ = write_rxr(tmp_path / "episodes", "val_unseen", [episode(START, GOAL)])
    out = tmp_path / "eval"
    assert cli_main(["eval", "--policy", "random", "--episodes", path, "--config", PRESET, "sim.max_steps=4",
                     "--out", str(out), "--batch", "1", "--no-refill", "--no-progress"]) == 0
    (record,) = [json.loads(line) for line in open(out / "results.jsonl")]
    sim = json.load(open(out / "provenance.json"))["producer"]["config"]["sim"]
    assert {k: sim[k] for k in ("agent_radius", "min_depth", "max_depth", "turn_angle", "allow_sliding")} == \
        {"agent_radius": 0.18, "min_depth": 0.5, "max_depth": 5.0, "turn_angle": 30.0, "allow_sliding": False}
    assert_ran_to_the_end([record], 4)
    # at most 1 m from the start: 3 m from the goal through the gap at 0.1 m, more than 7 m round by the door
    assert record["metrics"]["distance_to_goal"] > 6.0
