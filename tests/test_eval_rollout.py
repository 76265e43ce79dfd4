"""Jitted batched rollouts equal the imperative GridEnv loop (same actions, positions and metrics) for the oracle,
the random policy and the tiny streaming agent; one executable serves batches of other scenes and a short batch."""

import numpy as np
import pytest

from eval_helpers import all_episodes, assert_ran_to_the_end, checkpoint, scenes_dir, tiny_config
from streamvln_jax.eval import policies, rollout, runner
from streamvln_jax.vlnce.metrics import METRIC_KEYS
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.sim.gridworld import GridWorld

POSITION_TOL = 1e-5  # the same jitted float32 step, vmapped or not
METRIC_TOL = 1e-4  # float32 in-graph metrics vs the float64 NumPy ones of GridEnv.get_metrics


def run_both(spec, overrides, episodes, batch_size):
    config = tiny_config(*overrides)
    bundle = runner.build_policy(spec, config, batch_size)
    env = runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb)
    store = GridWorld().scene_store(env, scenes_dir(), [e.scene_id for e in episodes])
    program = rollout.Rollout(GridWorld(), env, bundle.jitted, bundle.params)
    jitted = []
    for start in range(0, len(episodes), batch_size):
        jitted += program(rollout.make_batch(store, episodes[start: start + batch_size], batch_size))
    reference = runner.run_imperative(GridEnv(episodes, scenes_dir(), env), bundle.make_imperative(), episodes)
    return jitted, reference, (program, store)


def assert_same(jitted, reference):
    assert len(jitted) == len(reference)
    for got, want in zip(jitted, reference):
        assert got["episode_id"] == want["episode_id"]
        assert got["actions"] == want["actions"], got["episode_id"]
        assert got["steps"] == want["steps"] == len(want["actions"])
        np.testing.assert_allclose(got["positions"], want["positions"], atol=POSITION_TOL)
        for key in METRIC_KEYS:
            np.testing.assert_allclose(got["metrics"][key], want["metrics"][key], rtol=METRIC_TOL, atol=METRIC_TOL,
                                       err_msg=f"{got['episode_id']} {key}")


def test_oracle_jitted_equals_imperative_and_compiles_once():
    episodes = all_episodes()[2:7]  # 5 episodes over 2 scenes: batches of 3 mix scenes, the last is short
    assert len({e.scene_id for e in episodes}) == 2
    jitted, reference, (program, _) = run_both("oracle", ["sim.max_steps=100"], episodes, batch_size=3)
    assert_same(jitted, reference)
    assert_ran_to_the_end(jitted, 100)
    assert program.compiles == 1  # two batches (other scenes, one padded row pair) -> one executable
    assert np.mean([r["metrics"]["success"] for r in jitted]) >= 0.8
    assert all(r["actions"][-1] == 0 for r in jitted if r["metrics"]["success"])


def test_random_jitted_equals_imperative():
    episodes = all_episodes()[:6]
    jitted, reference, (program, store) = run_both("random", ["sim.max_steps=40"], episodes, batch_size=4)
    assert_same(jitted, reference)
    assert_ran_to_the_end(jitted, 40)
    # the policy is seeded per episode, not per batch position
    alone = program(rollout.make_batch(store, episodes[5:6], 4))
    assert alone[0]["actions"] == jitted[5]["actions"]
    assert program.compiles == 1


def test_random_actions_mask_after_stop_and_are_uniform():
    import jax.numpy as jnp

    turns = np.stack([np.asarray(policies.random_actions(jnp.uint32(s), jnp.int32(t))) for s in range(40)
                      for t in range(5)])
    for actions in turns:
        stops = np.flatnonzero(actions == 0)
        if len(stops):
            assert (actions[stops[0] + 1:] == -1).all()
        assert ((actions >= 0) & (actions <= 3)).sum() >= 1
    counts = np.bincount(turns[:, 0], minlength=4)  # first entries are never masked
    assert counts.min() >= 25 and counts.sum() == 200  # about 50 each


def test_tiny_agent_jitted_equals_imperative():
    """12 turns of 3 actions (agent.actions_per_turn other than 4; 36 steps): the window start with memory at turn 8
    is included; one batch, one episode per scene. (At 4 actions per turn the agent's fixed scan is compared with
    the imperative loop in tests/test_eval_rollout_pruning.py, and its refill in tests/test_eval_refill.py.)"""
    episodes = [all_episodes()[i] for i in (0, 5)]
    jitted, reference, (program, _) = run_both(checkpoint(True), ["sim.max_steps=36", "agent.actions_per_turn=3"],
                                               episodes, batch_size=2)
    assert_same(jitted, reference)
    assert program.policy.actions_per_turn == 3 and program.turns == rollout.num_turns(36, 3) == 12
    assert all(r["steps"] == 36 for r in jitted)  # never_stop: runs to the step limit


def test_mask_after_stop():
    import jax.numpy as jnp

    actions = jnp.array([[1, 0, 2, 3], [0, 1, 1, 1], [2, 2, 2, 2], [3, 1, 2, 0]])
    want = np.array([[1, 0, -1, -1], [0, -1, -1, -1], [2, 2, 2, 2], [3, 1, 2, 0]])
    np.testing.assert_array_equal(np.asarray(policies.mask_after_stop(actions)), want)


@pytest.mark.parametrize("max_steps,turns", [(500, 125), (40, 10), (41, 11)])
def test_num_turns(max_steps, turns):
    assert rollout.num_turns(max_steps) == turns


def test_oracle_actions_per_turn_from_the_config():
    """agent.actions_per_turn other than 4 for the oracle (the agent: test_tiny_agent_jitted_equals_imperative):
    turns of that many actions, jitted equal to imperative."""
    episodes = [all_episodes()[i] for i in (0, 5)]
    jitted, reference, (program, _) = run_both("oracle", ["sim.max_steps=60", "agent.actions_per_turn=2"], episodes,
                                               batch_size=2)
    assert_same(jitted, reference)
    assert program.policy.actions_per_turn == 2
    assert program.turns == rollout.num_turns(60, 2) == 30
