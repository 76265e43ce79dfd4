"""Streaming agent: cache reuse equals recomputation, no recompiles, bounded memory, valid outputs, bad inputs."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax import model as M
from streamvln_jax.agent import StreamingAgent
from streamvln_jax.agent import turn as agent_turn
from streamvln_jax.config import load_config
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import never_stop_head as never_stop
from streamvln_jax.text import dialogue
from streamvln_jax.text.tokenizer import action_token_ids, build_tiny_tokenizer, special_ids

CFG = load_config("configs/tiny.yaml")
S = CFG.model.vision.image_size
INSTRUCTIONS = ["walk past the red sofa and stop at the door.", "turn left into the kitchen and stop."]
TOL = 1e-4


@pytest.fixture(scope="module")
def tokenizer():
    return build_tiny_tokenizer(INSTRUCTIONS, vocab_size=CFG.model.llm.vocab_size)


@pytest.fixture(scope="module")
def params(tokenizer):
    return never_stop(host_init_params(CFG.model, 0, "float32", 0.1), tokenizer)


def frames_for(turn, batch, seed=0):
    return np.random.default_rng([seed, turn]).integers(0, 256, (batch, S, S, 3), dtype=np.uint8)


def reference_hidden(params, tokenizer, agent, instruction, turn_frames, turn_log, window_first):
    """Rebuild the window's dialogue from scratch (as the official code builds it: window-start prompt, then the
    decoded actions, <|im_end|>\\n and each later turn's prompt) and run one full forward without cache.
    Returns the hidden states at every decision position of the window."""
    ids = special_ids(tokenizer)
    action_ids = action_token_ids(tokenizer)
    tpf, mem = CFG.model.tokens_per_frame, CFG.agent.memory_frames

    def encode(frames):
        x = (np.asarray(frames, np.float32) / 255.0 - 0.5) / 0.5
        return np.asarray(_encode(params, x))

    # Memory: frames at steps 0, t0/8, ..., 7 t0/8, t0 the window's first step
    # (docs/streamvln_facts.md, "Training windows", "Streaming inference").
    t0 = window_first * CFG.agent.actions_per_turn
    memory_turns = [s // CFG.agent.actions_per_turn for s in range(0, t0, max(t0 // mem, 1))] if t0 else []
    memory = encode([turn_frames[t] for t in memory_turns]).reshape(-1, CFG.model.llm.hidden_size) if t0 else None
    tokens, visual, decisions = [], [], []

    def add(piece, frame_tokens=None):
        for tid in piece:
            if tid == dialogue.MEMORY_PLACEHOLDER:
                tokens.extend([0] * (mem * tpf)); visual.extend(list(memory))
            elif tid == dialogue.IMAGE_PLACEHOLDER:
                tokens.extend([0] * tpf); visual.extend(list(frame_tokens))
            else:
                tokens.append(tid); visual.append(None)

    for k, (turn, phrase, actions) in enumerate(turn_log):
        frame_tokens = encode([turn_frames[turn]])[0]
        if k == 0:
            add(dialogue.encode_window_start(tokenizer, instruction, t0 > 0, phrase), frame_tokens)
        else:
            add([ids.im_end, ids.newline] + dialogue.encode_turn_prompt(tokenizer, phrase), frame_tokens)
        for i, a in enumerate(actions):
            decisions.append(len(tokens) - 1)
            if i < len(actions) - 1:
                add([action_ids[a]])
        add([action_ids[actions[-1]]])
    n = len(tokens)
    padded = np.zeros((1, PAD_TO), np.int32)
    padded[0, :n] = tokens
    embeds = np.array(M.embed_tokens(CFG.model, params, padded))[0]
    for j, v in enumerate(visual):
        if v is not None:
            embeds[j] = v
    mask = np.arange(PAD_TO)[None] < n
    hidden = _full_hidden(params, jnp.asarray(embeds[None]), mask)  # one compile for every window
    return np.asarray(hidden[0, decisions])


PAD_TO = 640
_encode = jax.jit(lambda p, x: M.encode_frames(CFG.model, p, x))
_full_hidden = jax.jit(lambda p, e, m: M.decoder_hidden(CFG.model, p, e, m))


@pytest.mark.parametrize("passes", [False, True], ids=["one_pass", "prefill_in_passes"])
def test_cached_turns_equal_full_recomputation_across_windows(params, tokenizer, passes, monkeypatch):
    if passes:  # 32-token prefill passes (agent.turn.sub_chunk), as a large batch runs its window starts
        monkeypatch.setattr(agent_turn, "PREFILL_TOKENS", 64)
    # the 7B defaults' bucketed window-start prefill and cache prefixes (configs/tiny.yaml has one of each)
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2, prefill_buckets=4, slot_buckets=4)
    assert agent_turn.slot_buckets(agent.static) == (256, 512, 768, 1024)
    assert (agent_turn.sub_chunk(agent.static, agent.static.start_chunk) < agent.static.start_chunk) == passes
    state = agent.reset(INSTRUCTIONS)
    turns = 20  # windows start at turns 0, 8 and 16: two boundaries
    logs = {0: [], 1: []}
    hidden = {0: [], 1: []}
    frames = {0: {}, 1: {}}
    for t in range(turns):
        rgb = frames_for(t, 2)
        turn = agent.turn(state, rgb)
        state, actions = turn.state, turn.actions
        assert (actions != 0).all() and (actions > 0).all()
        for r in range(2):
            frames[r][t] = rgb[r]
            logs[r].append((t, int(turn.phrase[r]), actions[r].tolist()))
            hidden[r].append(np.asarray(turn.hidden[r]))
        assert bool(turn.window_start[0]) == (t % 8 == 0)
    worst = 0.0
    for r in range(2):
        for first in (0, 8, 16):
            window = [x for x in logs[r] if first <= x[0] < first + 8]
            expected = reference_hidden(params, tokenizer, agent, INSTRUCTIONS[r], frames[r], window, first)
            got = np.concatenate([hidden[r][t] for t, _, _ in window])
            err = np.linalg.norm(got - expected) / np.linalg.norm(expected)
            worst = max(worst, err)
    assert worst < TOL, worst


@contextlib.contextmanager
def count_compilations():
    events = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def test_no_recompiles_across_episodes_windows_and_row_resets(params, tokenizer):
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2)
    state = agent.reset(INSTRUCTIONS)
    # Warm-up: a window start, a later turn and a row reset compile everything.
    for t in range(2):
        state, _ = agent.act(state, frames_for(t, 2))
    state = agent.reset_row(state, 1, INSTRUCTIONS[0])
    state, _ = agent.act(state, frames_for(2, 2))
    with count_compilations() as compiles:
        for episode in range(3):
            state = agent.reset(INSTRUCTIONS[::-1] if episode % 2 else INSTRUCTIONS)
            for t in range(40):
                if t == 20:  # a per-row reset mid-episode: row 0's windows now start at other turns than row 1's
                    state = agent.reset_row(state, 0, INSTRUCTIONS[1])
                state, actions = agent.act(state, frames_for(t, 2, seed=episode))
    assert compiles == [], f"{len(compiles)} compilations after warm-up"


def state_bytes(state):
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))


def test_memory_is_bounded_and_store_keeps_uniform_coverage(params, tokenizer):
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=1, frame_store_capacity=16)
    state = agent.reset(INSTRUCTIONS[:1])
    rgb = frames_for(0, 1)
    sizes = {}
    for t in range(1, 1001):
        state, actions = agent.act(state, rgb)
        assert (actions > 0).all()
        if t in (10, 1000):
            sizes[t] = state_bytes(state)
    assert sizes[10] == sizes[1000]
    count, stride = int(state.store_count[0]), int(state.store_stride[0])
    # Turns 0..999 with 16 slots: the store halves whenever it fills, ending with stride 128 (turns 0..896).
    assert count == 8 and stride == 128
    assert (count - 1) * stride <= 999 < count * stride
    assert not bool(state.cache.overflow[0])


def test_actions_are_valid_with_a_random_model(tokenizer):
    # An unmodified random model: it emits STOP sometimes; -1 must follow a STOP and nothing else. Batch 2, as
    # test_no_recompiles_across_episodes_windows_and_row_resets: the same program.
    params = host_init_params(CFG.model, 1, "float32", 0.5)
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2)
    state = agent.reset(INSTRUCTIONS)
    stopped = np.zeros(2, bool)
    for t in range(12):
        state, actions = agent.act(state, frames_for(t, 2))
        assert actions.shape == (2, 4) and actions.dtype == np.int32
        assert np.isin(actions, [-1, 0, 1, 2, 3]).all()
        for r in range(2):
            row = actions[r].tolist()
            if stopped[r]:
                assert row == [-1] * 4
                continue
            if 0 in row:
                k = row.index(0)
                assert row[k + 1:] == [-1] * (3 - k) and -1 not in row[:k]
                stopped[r] = True
            else:
                assert -1 not in row
    assert stopped.any()  # the check above was exercised


def test_official_eval_style_and_any_image_size(params, tokenizer):
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=1, prompt_style="official_eval",
                           repetition_penalty=1.05)
    state = agent.reset(INSTRUCTIONS[:1])
    state, actions = agent.act(state, np.zeros((1, 480, 640, 3), np.uint8))  # resized on the host
    assert actions.shape == (1, 4) and (actions > 0).all()


def test_bad_inputs_give_clear_errors(params, tokenizer):
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2)
    state = agent.reset(INSTRUCTIONS)
    with pytest.raises(ValueError, match="rgb must be uint8 \\[B, H, W, 3\\]"):
        agent.act(state, np.zeros((2, S, S), np.uint8))
    with pytest.raises(ValueError, match="rgb must be uint8, got dtype float32"):
        agent.act(state, np.zeros((2, S, S, 3), np.float32))
    with pytest.raises(ValueError, match="rgb has 3 rows but the agent's batch size is 2"):
        agent.act(state, np.zeros((3, S, S, 3), np.uint8))
    with pytest.raises(IndexError, match="row 2 is out of range for batch size 2"):
        agent.reset_row(state, 2, "go.")
    with pytest.raises(ValueError, match="list of 2 instructions"):
        agent.reset(["only one"])
    cut, truncated = agent.fit_instruction("walk " * 500)  # too long: cut to the budget, never refused
    assert truncated and ("walk " * 500).startswith(cut) and agent.fit_instruction(cut) == (cut, False)
    assert agent.fit_instruction("go.") == ("go.", False)
    with pytest.raises(TypeError, match="unknown agent option"):
        StreamingAgent(CFG, params, tokenizer, batch_size=1, windows=3)
    with pytest.raises(ValueError, match="agent.cache_capacity=256 is too small"):
        StreamingAgent(CFG, params, tokenizer, batch_size=1, cache_capacity=256)
    for key in ("prefill_buckets", "slot_buckets"):
        with pytest.raises(ValueError, match=f"agent.{key} must be in"):
            StreamingAgent(CFG, params, tokenizer, batch_size=1, **{key: 0})


def test_rows_not_stepped_keep_their_state(params, tokenizer):
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2)
    mixed = agent.reset(INSTRUCTIONS)
    ref = agent.reset(INSTRUCTIONS)
    row1_actions, ref_actions = [], []
    for t in range(10):
        # Row 0 steps every call, row 1 only on even calls (it sees frames 0, 2, 4, ...).
        mixed, actions = agent.act(mixed, frames_for(t, 2), rows=np.array([True, t % 2 == 0]))
        if t % 2:
            assert (actions[1] == -1).all()
        else:
            row1_actions.append(actions[1].tolist())
            ref, actions_ref = agent.act(ref, frames_for(t, 2))
            ref_actions.append(actions_ref[1].tolist())
    assert row1_actions == ref_actions
    assert int(mixed.turn[0]) == 10 and int(mixed.turn[1]) == 5
    assert np.allclose(np.asarray(mixed.store_tokens[1]), np.asarray(ref.store_tokens[1]))
