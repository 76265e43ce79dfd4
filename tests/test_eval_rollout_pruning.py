"""Evaluation with voxel pruning (agent.pruning = memory | all): the jitted rollout renders depth with the frame,
computes each row's camera pose and the intrinsics, and equals the imperative GridEnv loop action for action over
9 turns (a window start with memory); one executable serves two batches; `eval` writes results with pruning
counts, and the counts match the plain arithmetic of what a window's context holds."""

import json
import os

import numpy as np
import pytest

from eval_helpers import all_episodes, checkpoint, episodes_path, scenes_dir, tiny_config
from streamvln_jax.eval import policies, rollout, runner
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.sim.gridworld import GridWorld

TURNS = 9  # turn 8 starts the second window, with 8 memory frames
# 0.5 m voxels prune at the tiny 112 px frames (configs/tiny.yaml runs one prefill length: compaction is the
# agent's own tests' business, tests/test_agent_pruning.py)
PRUNE = ["sim.max_steps=36", "agent.voxel_size=0.5"]
DEPTH_TOL = 2e-6  # relative: the same float32 render, in the rollout's program or in GridEnv's step


def expected_context_tokens(turns: int, memory: int, window: int, tpf: int) -> tuple[int, int]:
    """(memory tokens at window starts with memory, visual tokens of the context summed over turns), by counting:
    the context holds the memory frames (from the second window on) and the window's frames so far."""
    memory_tokens = sum(memory * tpf for t in range(turns) if t % window == 0 and t > 0)
    visual = sum(((memory if t >= window else 0) + t % window + 1) * tpf for t in range(turns))
    return memory_tokens, visual


def imperative(bundle, env, episodes, genv=None):
    genv = genv or GridEnv(episodes, scenes_dir(), env)
    return runner.run_imperative(genv, bundle.make_imperative(), episodes)


def check_against_imperative(jitted, reference, config):
    a, tpf = config.agent, config.model.tokens_per_frame
    memory_tokens, visual_tokens = expected_context_tokens(TURNS, a.memory_frames, a.window_turns, tpf)
    assert [r["episode_id"] for r in jitted] == [r["episode_id"] for r in reference]
    for got, want in zip(jitted, reference):
        assert got["actions"] == want["actions"], got["episode_id"]
        assert len(got["actions"]) == 4 * TURNS  # never_stop: runs to the step limit
        assert got["pruning"] == want["pruning"], got["episode_id"]
        counts = got["pruning"]
        assert counts["memory_tokens"] == memory_tokens and counts["visual_tokens"] == visual_tokens
        assert 0 < counts["memory_kept"] < memory_tokens  # something pruned, something kept


def test_eval_cli_with_memory_pruning_equals_imperative(tmp_path):
    """`streamvln-jax eval CKPT ... agent.pruning=memory` over 3 episodes at batch 2 (two batches, the second
    with a padding row)."""
    from streamvln_jax import cli

    out = str(tmp_path / "eval")
    overrides = PRUNE + ["agent.pruning=memory"]
    code = cli.main(["eval", "--policy", checkpoint(True), "--episodes", episodes_path("val_unseen"), "--batch", "2",
                     "--limit", "3", "--out", out, "--no-progress", *overrides])
    assert code in (0, None)
    with open(os.path.join(out, "results.jsonl"), encoding="utf-8") as f:
        jitted = [json.loads(line) for line in f]
    with open(os.path.join(out, "summary.json"), encoding="utf-8") as f:
        summary = json.load(f)
    assert len(jitted) == 3 and summary["episodes"] == 3 and 0 < summary["memory_pruned"] < 1

    bundle = runner.build_policy(checkpoint(True), tiny_config(*overrides), 2)
    assert bundle.jitted.needs_depth and bundle.make_imperative().needs_depth
    env = runner.sim_params_for(GridWorld(), bundle.config, True)
    by_id = {e.episode_id: e for e in all_episodes() if e.scene_id == jitted[0]["scene_id"]}
    reference = imperative(bundle, env, [by_id[r["episode_id"]] for r in jitted])
    check_against_imperative(jitted, reference, bundle.config)
    # streaming frames are never pruned in "memory" mode: visual kept = all streaming tokens + memory kept
    for r in jitted:
        p = r["pruning"]
        assert p["visual_tokens"] - p["visual_kept"] == p["memory_tokens"] - p["memory_kept"]
    from streamvln_jax.agent.lanes import with_default_lanes
    from streamvln_jax.eval import refill

    # the CLI's program: episode refill (configs/tiny.yaml has no default lanes; tests/test_eval_refill.py runs
    # refill with lanes)
    cli_bundle = runner.build_policy(checkpoint(True), with_default_lanes(tiny_config(*overrides), 2), 2)
    program = refill.RefillRollout(GridWorld(), env, cli_bundle.jitted, cli_bundle.params, batch_size=2)
    assert program.compiles == 1


def test_all_pruning_jitted_equals_imperative_and_compiles_once():
    """"all" also prunes the window's streaming frames; 3 episodes over 2 scenes in two batches of 2 (the second
    with a padding row)."""
    overrides = PRUNE + ["agent.pruning=all"]
    episodes = [all_episodes()[i] for i in (0, 5, 6)]
    bundle = runner.build_policy(checkpoint(True), tiny_config(*overrides), 2)
    env = runner.sim_params_for(GridWorld(), bundle.config, True)
    store = GridWorld().scene_store(env, scenes_dir(), [e.scene_id for e in episodes])
    program = rollout.Rollout(GridWorld(), env, bundle.jitted, bundle.params)
    jitted = program(rollout.make_batch(store, episodes[:2], 2)) + program(rollout.make_batch(store, episodes[2:], 2))
    assert program.compiles == 1
    genv = GridEnv(episodes, scenes_dir(), env)
    check_against_imperative(jitted, imperative(bundle, env, episodes, genv), bundle.config)
    # streaming frames are pruned too: more visual tokens go than memory tokens alone
    assert any(r["pruning"]["visual_tokens"] - r["pruning"]["visual_kept"]
               > r["pruning"]["memory_tokens"] - r["pruning"]["memory_kept"] for r in jitted)
    check_geometry(genv, env, episodes[1])


def check_geometry(genv, env, episode):
    """The rollout's depth and pose of a row equal what ImperativeAgent reads from GridEnv's observation, and the
    pose is the camera's: centre at the agent + camera height, optical axis habitat's forward (-z) turned by yaw."""
    import jax

    from streamvln_jax.sim import core

    obs = genv.reset(episode)
    for action in (2, 1, 1, 3):
        obs = genv.step(action)
    depth, pose, k = policies.observation_geometry(genv, obs)
    assert depth.dtype == pose.dtype == k.dtype == np.float32
    state = genv._state  # the simulator state GridEnv is at
    _, metres = jax.jit(core.render, static_argnums=0)(env, core.to_device(genv._scene_np), state.position, state.yaw)
    np.testing.assert_allclose(np.asarray(metres)[..., 0], depth, rtol=DEPTH_TOL)
    np.testing.assert_allclose(np.asarray(GridWorld().camera_pose(env, state)), pose, atol=1e-6)
    yaw = float(state.yaw)
    np.testing.assert_allclose(pose[:3, 3], np.asarray(state.position) + [0, env.camera_height, 0], atol=1e-6)
    np.testing.assert_allclose(pose[:3, 2], [-np.sin(yaw), 0, -np.cos(yaw)], atol=1e-6)
    np.testing.assert_array_equal(k, np.asarray(GridWorld().intrinsics(env)))


@pytest.mark.parametrize("turns,memory,window,tpf,want",
                         [(9, 8, 8, 4, (32, 4 * (36 + 9))), (3, 2, 2, 1, (2, 1 + 2 + 3))])
def test_expected_context_tokens(turns, memory, window, tpf, want):
    assert expected_context_tokens(turns, memory, window, tpf) == want
