"""Instruction-prefix reuse (agent.reuse_instruction_prefix): a later window start keeps the row's system +
instruction KV and prefills only what follows; every turn's action logits equal a full re-prefill's at float32
(pruning none without lanes, memory and all with lanes; rows out of phase), with one executable. A small agent
(1 layer, 2-turn windows, 2 memory frames) keeps the compiles short."""

import dataclasses

import jax
import numpy as np
import pytest

from streamvln_jax.agent import StreamingAgent
from streamvln_jax.agent.step import agent_step
from streamvln_jax.agent.prompts import start_variants
from streamvln_jax.agent.turn import instruction_prefix_len
from streamvln_jax.config import load_config
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import never_stop_head
from streamvln_jax.text.tokenizer import build_tiny_tokenizer
from test_agent_pruning import K, PRUNE, geometry_for

BASE = load_config("configs/tiny.yaml")
CFG = dataclasses.replace(
    BASE, model=dataclasses.replace(BASE.model, llm=dataclasses.replace(BASE.model.llm, num_layers=1),
                                    vision=dataclasses.replace(BASE.model.vision, num_layers=1)),
    agent=dataclasses.replace(BASE.agent, window_turns=2, memory_frames=2, frame_store_capacity=8,
                              cache_capacity=512, prefill_buckets=2))
S = CFG.model.vision.image_size
INSTRUCTIONS = ["walk past the red sofa and stop at the door.", "turn left into the kitchen and stop.",
                "go up the stairs and wait by the plant."]
B = len(INSTRUCTIONS)
TURNS = 5  # window starts at turns 0, 2, 4 (the later two reuse the prefix)
LOGIT_TOL = 1e-5  # float32: the prefix's KV computed in the first window vs again in a full re-prefill


@pytest.fixture(scope="module")
def setup():
    tokenizer = build_tiny_tokenizer(INSTRUCTIONS, vocab_size=CFG.model.llm.vocab_size)
    params = never_stop_head(host_init_params(CFG.model, 0, "float32", 0.1), tokenizer)
    return tokenizer, params


def play(setup, reuse, pruning, start_lanes):
    """Each row's action logits per turn of its episode (row r joins at loop step r: out of phase), the prefill
    token counters and the step's compile count per loop step."""
    tokenizer, params = setup
    options = dict(PRUNE) if pruning != "none" else {}
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=B, start_lanes=start_lanes, pruning=pruning,
                           reuse_instruction_prefix=reuse, **options)
    state = agent.reset(INSTRUCTIONS)
    step = jax.jit(agent_step, static_argnums=0, donate_argnums=2)
    taken = np.zeros(B, int)
    log = [[] for _ in range(B)]
    compiles = []
    for k in range(100):
        rows = (taken < TURNS) & (np.arange(B) <= k)
        if not rows.any():
            break
        pixels = np.stack([np.random.default_rng([r, t]).integers(0, 256, (S, S, 3), dtype=np.uint8)
                           for r, t in enumerate(taken)])
        geometry = [geometry_for(int(t) + 3 * r) for r, t in enumerate(taken)]
        turn = step(agent.static, agent.params, state, pixels, rows, np.stack([g[0] for g in geometry]),
                             np.stack([g[1] for g in geometry]).astype(np.float32), np.broadcast_to(K, (B, 4, 4)))
        state = turn.state
        for r in np.flatnonzero(rows & ~np.asarray(turn.waiting)):
            log[r].append(np.asarray(turn.action_logits[r]))
            taken[r] += 1
        compiles.append(step._cache_size())
    tokens = state.prefill_tokens
    return log, np.array([tokens.computed, tokens.needed]), compiles


@pytest.mark.parametrize("pruning,start_lanes", [("none", ()), ("memory", (1, 2)), ("all", (1, 2))])
def test_reuse_equals_full_reprefill(setup, pruning, start_lanes):
    full, full_tokens, _ = play(setup, False, pruning, start_lanes)
    reused, tokens, compiles = play(setup, True, pruning, start_lanes)
    for r in range(B):
        assert len(reused[r]) == len(full[r]) == TURNS
        for t, (a, b) in enumerate(zip(reused[r], full[r])):
            np.testing.assert_allclose(a, b, rtol=0, atol=LOGIT_TOL, err_msg=f"row {r} turn {t}")
    # the same tokens are needed; reuse computes fewer (the prefix of 2 later window starts per row is skipped)
    assert tokens[1] == full_tokens[1]
    assert tokens[0] < full_tokens[0]
    assert compiles[-1] == compiles[1]  # reusing and full window starts, later turns: no recompile after the first


def test_prefix_is_shared_by_every_window_start_variant(setup):
    tokenizer, params = setup
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=B)
    state = agent.reset(INSTRUCTIONS)
    prefix = np.asarray(instruction_prefix_len(state))
    for r, text in enumerate(INSTRUCTIONS):
        variants = [v for row in start_variants(tokenizer, text, "train") for v in row]
        p = prefix[r]
        assert all(v[:p] == variants[0][:p] for v in variants) and len({v[p] for v in variants}) > 1
        assert all(min(v[:p]) >= 0 for v in variants)  # no placeholder (negative id) in the prefix
        assert max(len(v) for v in variants) - p <= agent.static.layout.start_suffix


def test_truncate_rows():
    cache = kvc.init_cache(CFG.model, 2, 8)
    cache = dataclasses.replace(cache, valid=cache.valid.at[:, :6].set(True), length=cache.length + 6,
                                overflow=cache.overflow.at[1].set(True))
    cut = kvc.truncate_rows(cache, np.array([False, True]), np.array([0, 3]))
    np.testing.assert_array_equal(cut.valid.sum(axis=1), [6, 3])
    np.testing.assert_array_equal(cut.length, [6, 3])
    np.testing.assert_array_equal(cut.overflow, [False, False])
