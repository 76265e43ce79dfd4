"""Episode refill (eval.refill): B rows play a whole list of episodes, a finished row pulls the next one; every
episode's record equals running it alone (the imperative batch-1 loop, and the fixed-scan rollout), one
executable serves every call, a resumed shorter list and a list with a padding tail; records stream per call."""

import math

import pytest

from eval_helpers import all_episodes, assert_ran_to_the_end, checkpoint, scenes_dir, tiny_config
from streamvln_jax.eval import refill, rollout, runner
from streamvln_jax.sim.gridenv import GridEnv
from streamvln_jax.sim.gridworld import GridWorld
from test_eval_rollout import assert_same

PRUNE = ["agent.voxel_size=0.5"]  # as tests/test_eval_rollout_pruning.py


def setup(spec, overrides, batch_size, records_per_call):
    config = tiny_config(*overrides)
    bundle = runner.build_policy(spec, config, batch_size)
    env = runner.sim_params_for(GridWorld(), bundle.config, bundle.jitted.needs_rgb)
    store = GridWorld().scene_store(env, scenes_dir(), [e.scene_id for e in all_episodes()])
    program = refill.RefillRollout(GridWorld(), env, bundle.jitted, bundle.params, batch_size=batch_size,
                                   records_per_call=records_per_call)
    return bundle, env, store, program


def test_oracle_refill_equals_fixed_scan_and_streams_per_call():
    episodes = all_episodes()  # 8 episodes over 2 scenes, 34 to 94 steps
    bundle, env, store, program = setup("oracle", ["sim.max_steps=100"], batch_size=3, records_per_call=2)
    batches = list(program.record_batches(store, episodes))
    assert all(1 <= len(c) <= 2 + 3 for c in batches) and len(batches) >= 3  # bounded output per call
    order = [(e.scene_id, e.episode_id) for e in episodes]
    got = sorted((r for c in batches for r in c), key=lambda r: order.index((r["scene_id"], r["episode_id"])))
    fixed = rollout.Rollout(GridWorld(), env, bundle.jitted, bundle.params)
    want = []
    for start in range(0, len(episodes), 3):
        want += fixed(rollout.make_batch(store, episodes[start: start + 3], 3))
    assert_same(got, want)
    assert_ran_to_the_end(got, 100)
    # one row-turn per turn an episode took (4 actions each but the last), and less than the fixed scan computes
    turns = sum(math.ceil(r["steps"] / 4) for r in got)
    assert program.utilisation["useful_turns"] == turns
    assert program.utilisation["row_turns"] < 3 * fixed.turns * 3
    # a resumed run (the last 5 episodes) reuses the executable; the table pads to the same size
    again = program(store, episodes[3:])
    assert_same(again, want[3:])
    assert program.compiles == 1
    table = refill.build_table(store, bundle.jitted, episodes[3:])
    assert int(table.count) == 5 and table.scene_index.shape == (refill.TABLE_MULTIPLE,)


def test_random_refill_equals_imperative():
    episodes = all_episodes()
    bundle, env, store, program = setup("random", ["sim.max_steps=40"], batch_size=2, records_per_call=3)
    got = program(store, episodes)
    reference = runner.run_imperative(GridEnv(episodes, scenes_dir(), env), bundle.make_imperative(), episodes)
    assert_same(got, reference)
    assert_ran_to_the_end(got, 40)
    assert program.compiles == 1


@pytest.mark.parametrize("pruning,lanes", [("memory", "[]"), ("all", "[1]")])
def test_tiny_agent_refill_equals_batch1(pruning, lanes):
    """The agent, with STOPs (episodes end at different turns, rows refill mid-run), 9 turns at most: a refilled
    row starts its episode from the agent's per-row reset exactly like a fresh batch-1 agent. Pruning also
    restarts the row's voxel map and pruning counts. With one window-start lane, a second starter waits a turn
    (the simulator does not advance it) and still takes the same actions."""
    episodes = [all_episodes()[i] for i in (0, 1, 5, 6, 2)]
    overrides = ["sim.max_steps=36", f"agent.pruning={pruning}", f"agent.start_lanes={lanes}"] + PRUNE
    bundle, env, store, program = setup(checkpoint(False), overrides, batch_size=2, records_per_call=2)
    got = program(store, episodes)
    reference = runner.run_imperative(GridEnv(episodes, scenes_dir(), env), bundle.make_imperative(), episodes)
    assert_same(got, reference)
    assert_ran_to_the_end(got, 36)
    if lanes != "[]":  # the fixed scan would leave the rows that waited short of the step limit: it refuses
        with pytest.raises(ValueError, match="window-start lanes"):
            rollout.Rollout(GridWorld(), env, bundle.jitted, bundle.params)
    if pruning != "none":
        assert [r["pruning"] for r in got] == [r["pruning"] for r in reference]
    assert program.compiles == 1
    assert program.utilisation["useful_turns"] == sum(math.ceil(r["steps"] / 4) for r in got)
