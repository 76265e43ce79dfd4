"""Window-start lanes (agent.lanes, which agent_step runs with agent.start_lanes): with at most P window starts per
turn, every row takes exactly the actions (and action logits) it takes with whole-batch window starts, when each row
sees the same frame at the same turn of its own episode (a row that waits sees its frame again next turn); pruning
none, memory and all; one executable. The agent is test_agent_prefix.py's small one (1 layer, 2-turn windows, 2 memory
frames, 2 prefill buckets): window starts at turns 0, 2 and 4, the later two with memory, and its lane runs are
the same programs as that file's reuse runs (one compile per session with the shared compilation cache)."""

import dataclasses

import jax
import numpy as np
import pytest

from streamvln_jax.agent import StreamingAgent
from streamvln_jax.agent import lanes
from streamvln_jax.agent.step import agent_step
from streamvln_jax.config import load_config
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import never_stop_head
from streamvln_jax.text.tokenizer import build_tiny_tokenizer
from test_agent_prefix import CFG as SMALL
from test_agent_prefix import INSTRUCTIONS
from test_agent_pruning import K, PRUNE, geometry_for

CFG = load_config("configs/tiny.yaml")
S = SMALL.model.vision.image_size
B = len(INSTRUCTIONS)
TURNS = 5  # window starts at turns 0, 2 and 4 (the later two with memory)
LOGIT_TOL = 1e-4  # float32; a P-row prefill vs the B-row one: the same sums, other batch shapes


@pytest.fixture(scope="module")
def setup():
    tokenizer = build_tiny_tokenizer(INSTRUCTIONS, vocab_size=SMALL.model.llm.vocab_size)
    params = never_stop_head(host_init_params(SMALL.model, 0, "float32", 0.1), tokenizer)
    return tokenizer, params


def play(setup, start_lanes, pruning):
    """Each row's (actions, action logits) per turn of its episode, waits per row, and the step's compile count."""
    tokenizer, params = setup
    options = dict(PRUNE) if pruning != "none" else {}
    agent = StreamingAgent(SMALL, params, tokenizer, batch_size=B, start_lanes=start_lanes, pruning=pruning,
                           **options)
    state = agent.reset(INSTRUCTIONS)
    step = jax.jit(agent_step, static_argnums=0, donate_argnums=2)
    taken = np.zeros(B, int)
    log = [[] for _ in range(B)]
    waits = np.zeros(B, int)
    compiles = []
    while (taken < TURNS).any():
        pixels = np.stack([np.random.default_rng([r, t]).integers(0, 256, (S, S, 3), dtype=np.uint8)
                           for r, t in enumerate(taken)])
        geometry = [geometry_for(int(t) + 3 * r) for r, t in enumerate(taken)]
        depth = np.stack([g[0] for g in geometry])
        pose = np.stack([g[1] for g in geometry]).astype(np.float32)
        turn = step(agent.static, agent.params, state, pixels, taken < TURNS, depth, pose,
                    np.broadcast_to(K, (B, 4, 4)))
        state, waiting = turn.state, np.asarray(turn.waiting)
        for r in range(B):
            if taken[r] < TURNS and not waiting[r]:
                log[r].append((np.asarray(turn.actions[r]), np.asarray(turn.action_logits[r])))
                taken[r] += 1
            waits[r] += int(waiting[r])
        compiles.append(step._cache_size())
    return log, waits, compiles


@pytest.mark.parametrize("pruning", ["none", "memory", "all"])
def test_lanes_take_the_same_actions_as_the_whole_batch(setup, pruning):
    whole, whole_waits, _ = play(setup, (), pruning)
    lane, lane_waits, compiles = play(setup, (1, 2), pruning)
    assert whole_waits.sum() == 0
    assert lane_waits.tolist() == [0, 0, 1]  # 3 starters, 2 lanes: the last row waits one turn, then is out of phase
    assert compiles[-1] == compiles[1]  # both lane counts and the waits: no recompile after the first turns
    for r in range(B):
        assert len(lane[r]) == len(whole[r]) == TURNS
        for t, ((a_lane, l_lane), (a_whole, l_whole)) in enumerate(zip(lane[r], whole[r])):
            np.testing.assert_array_equal(a_lane, a_whole, err_msg=f"row {r} turn {t}")
            np.testing.assert_allclose(l_lane, l_whole, rtol=LOGIT_TOL, atol=LOGIT_TOL, err_msg=f"row {r} turn {t}")


def test_lane_counts():
    st = dataclasses.replace(StreamingAgentStatic(), batch_size=4)
    assert lanes.lane_counts(dataclasses.replace(st, agent=dataclasses.replace(st.agent, start_lanes=(8, 1, 2)))) \
        == (1, 2, 4)
    assert lanes.lane_counts(st) == ()
    with pytest.raises(ValueError, match="start_lanes"):
        lanes.lane_counts(dataclasses.replace(st, agent=dataclasses.replace(st.agent, start_lanes=(0,))))


def StreamingAgentStatic():
    from streamvln_jax.agent.state import AgentStatic

    return AgentStatic(model=CFG.model, agent=CFG.agent, layout=None, batch_size=1)


def test_default_lanes():
    assert [lanes.default_lanes(b) for b in (1, 2, 8, 32, 64)] == [(), (1, 2), (1, 2, 4), (1, 2, 4, 8),
                                                                   (1, 2, 4, 8, 16)]
    on = load_config("configs/streamvln_7b.yaml")  # the default: automatic lanes
    assert lanes.with_default_lanes(on, 32).agent.start_lanes == (1, 2, 4, 8)
    explicit = dataclasses.replace(on, agent=dataclasses.replace(on.agent, start_lanes=(2,)))
    assert lanes.with_default_lanes(explicit, 32).agent.start_lanes == (2,)
    assert not CFG.agent.auto_lanes  # configs/tiny.yaml turns them off (each lane count is a prefill to compile)
    assert lanes.with_default_lanes(CFG, 32).agent.start_lanes == ()
    tiny_explicit = dataclasses.replace(CFG, agent=dataclasses.replace(CFG.agent, start_lanes=(1, 2)))
    assert lanes.with_default_lanes(tiny_explicit, 32).agent.start_lanes == (1, 2)
