"""The agent with voxel pruning: masked slots == the sequence with the pruned tokens removed (positions kept),
the cache's validity follows Algorithm 1, no recompiles, bounded memory, clear errors."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax import model as M
from streamvln_jax.agent import StreamingAgent, token_voxel_ids
from streamvln_jax.config import load_config
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import never_stop_head as never_stop
from streamvln_jax.sim import camera_to_world
from streamvln_jax.vlnce.camera import intrinsics_values
from streamvln_jax.text import dialogue
from streamvln_jax.text.tokenizer import action_token_ids, build_tiny_tokenizer, special_ids
from test_pruning import algorithm1

CFG = load_config("configs/tiny.yaml")
S = CFG.model.vision.image_size
G = CFG.model.pooled_grid
TPF, MEM, WIN = CFG.model.tokens_per_frame, CFG.agent.memory_frames, CFG.agent.window_turns
INSTRUCTION = "walk past the red sofa and stop at the door."
TOL = 1e-4  # relative L2 of decision hidden states, float32
FX, FY, CX, CY = intrinsics_values(S, S, 79.0)
K = np.array([[FX, 0, CX, 0], [0, FY, CY, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
# pruned memory tokens compacted away at the window start (prefill_buckets=4, the 7B default; configs/tiny.yaml
# has one full-length chunk, where they are masked in place: see the next test)
PRUNE = dict(voxel_size=0.5, prune_threshold=0.25, prefill_buckets=4)


@pytest.fixture(scope="module")
def tokenizer():
    return build_tiny_tokenizer([INSTRUCTION], vocab_size=CFG.model.llm.vocab_size)


def model_with_layers(n):
    return dataclasses.replace(CFG.model, llm=dataclasses.replace(CFG.model.llm, num_layers=n))


def geometry_for(turn):
    """A camera revisiting three poses in front of the wall z = -3 (so frames repeat each other's voxels), with a
    hole of zero depth that moves (invalid tokens)."""
    place = turn % 3
    pose = np.asarray(camera_to_world(jnp.array([0.3 * place, 0.0, 0.1 * (turn % 2)]), 0.12 * (place - 1), 1.25))
    vv, uu = np.mgrid[0:S, 0:S].astype(np.float64)
    rays = np.stack([(uu - CX) / FX, (vv - CY) / FY, np.ones_like(uu)], -1) @ pose[:3, :3].T.astype(np.float64)
    depth = ((-3.0 - pose[2, 3]) / rays[..., 2]).astype(np.float32)
    r = (turn * 5) % (S - 28)
    depth[r:r + 28, r:r + 28] = 0.0
    return depth, pose


def frame_for(turn):
    return np.random.default_rng(turn).integers(0, 256, (1, S, S, 3), dtype=np.uint8)


def voxels_for(turn, origin, voxel):
    """The test's own voxel ids of a turn's frame, relative to the episode's first camera position."""
    return _voxels_for(turn, tuple(np.asarray(origin).tolist()), voxel)


@functools.lru_cache(maxsize=None)
def _voxels_for(turn, origin, voxel):
    depth, pose = geometry_for(turn)
    rel = pose.copy()
    rel[:3, 3] -= origin
    return np.asarray(token_voxel_ids(jnp.asarray(depth[None]), jnp.asarray(K[None]), jnp.asarray(rel[None]),
                                      voxel, grid=(G, G)))[0].reshape(-1)


def run_agent(params, tokenizer, model_cfg, turns, **options):
    cfg = dataclasses.replace(CFG, model=model_cfg)
    agent = StreamingAgent(cfg, params, tokenizer, batch_size=1, **options)
    state = agent.reset([INSTRUCTION])
    log = []
    for t in range(turns):
        depth, pose = geometry_for(t)
        turn = agent.turn(state, frame_for(t), depth[None], pose[None], K[None])
        state = turn.state
        log.append(dict(phrase=int(turn.phrase[0]), actions=turn.actions[0].tolist(),
                        hidden=np.asarray(turn.hidden[0]), slots=np.asarray(state.context_slots[0]),
                        valid=np.asarray(state.cache.valid[0]), length=int(state.cache.length[0])))
    return agent, log


def context_voxels(first, upto, origin, voxel):
    """[MEM + WIN, TPF] the window's context voxel map as of turn `upto` (memory frames, then streaming frames)."""
    t0 = first * CFG.agent.actions_per_turn
    ctx = np.full((MEM + WIN, TPF), -1, np.int64)
    if t0:
        for m, step in enumerate(range(0, t0, max(t0 // MEM, 1))):
            ctx[m] = voxels_for(step // CFG.agent.actions_per_turn, origin, voxel)
    for k in range(first, upto + 1):
        ctx[MEM + k - first] = voxels_for(k, origin, voxel)
    return ctx


def reference_hidden(params, tokenizer, model_cfg, log, first, upto, keep):
    """Full forward without cache over the window's dialogue up to turn `upto`, with the tokens pruned by `keep`
    [MEM + WIN, TPF] removed and the RoPE positions of the rest kept; hidden states at turn `upto`'s decisions."""
    ids, action_ids = special_ids(tokenizer), action_token_ids(tokenizer)

    def enc(turns):
        x = (np.stack([frame_for(t)[0] for t in turns]).astype(np.float32) / 255.0 - 0.5) / 0.5
        return np.asarray(_encode(model_cfg, params, jnp.asarray(x)))

    t0 = first * CFG.agent.actions_per_turn
    memory = enc([s // CFG.agent.actions_per_turn for s in range(0, t0, max(t0 // MEM, 1))]) if t0 else None
    tokens, visual, owner, decisions = [], [], [], []  # owner: (context frame, token) of a visual slot

    def add(piece, frame_index=None, frame_tokens=None):
        for tid in piece:
            if tid == dialogue.MEMORY_PLACEHOLDER:
                for m in range(MEM):
                    for j in range(TPF):
                        tokens.append(0); visual.append(memory[m, j]); owner.append((m, j))
            elif tid == dialogue.IMAGE_PLACEHOLDER:
                for j in range(TPF):
                    tokens.append(0); visual.append(frame_tokens[j]); owner.append((frame_index, j))
            else:
                tokens.append(tid); visual.append(None); owner.append(None)

    for k in range(first, upto + 1):
        entry = log[k]
        frame_tokens = enc([k])[0]
        if k == first:
            add(dialogue.encode_window_start(tokenizer, INSTRUCTION, t0 > 0, entry["phrase"]), MEM, frame_tokens)
        else:
            add([ids.im_end, ids.newline] + dialogue.encode_turn_prompt(tokenizer, entry["phrase"]),
                MEM + k - first, frame_tokens)
        for i, a in enumerate(entry["actions"]):
            if k == upto:
                decisions.append(len(tokens) - 1)
            if i < len(entry["actions"]) - 1:
                add([action_ids[a]])
        add([action_ids[entry["actions"][-1]]])
    kept = [i for i, o in enumerate(owner) if o is None or keep[o]]
    assert len(kept) < len(tokens)  # the check is about pruned tokens: some must be pruned
    pad = 640
    emb = np.zeros((1, pad, model_cfg.llm.hidden_size), np.float32)
    table = np.asarray(M.embed_tokens(model_cfg, params, jnp.asarray([tokens])))[0]
    positions = np.full((1, pad), 10**6, np.int32)
    for n, i in enumerate(kept):
        emb[0, n] = visual[i] if visual[i] is not None else table[i]
        positions[0, n] = i
    mask = np.arange(pad)[None] < len(kept)
    hidden = np.asarray(_full_hidden(model_cfg, params, jnp.asarray(emb), jnp.asarray(mask), jnp.asarray(positions)))
    where = {i: n for n, i in enumerate(kept)}
    return hidden[0, [where[d] for d in decisions]]


_full_hidden = jax.jit(M.decoder_hidden, static_argnums=0)
_encode = jax.jit(M.encode_frames, static_argnums=0)


def relative_error(got, expected):
    return float(np.linalg.norm(got - expected) / np.linalg.norm(expected))


def check_cache_validity(entry, keep):
    """Every context token that has a slot is valid in the cache exactly when Algorithm 1 keeps it."""
    slots = entry["slots"]
    has = slots >= 0
    np.testing.assert_array_equal(entry["valid"][slots[has]], keep[has])


def test_memory_pruning_equals_removing_the_pruned_tokens(tokenizer):
    model_cfg = model_with_layers(2)
    params = never_stop(host_init_params(model_cfg, 0, "float32", 0.1), tokenizer)
    turns, stride = 12, 4  # windows at 0 and 8; two groups among the 8 memory frames
    _, log = run_agent(params, tokenizer, model_cfg, turns, pruning="memory", prune_stride=stride, **PRUNE)
    origin = geometry_for(0)[1][:3, 3]
    worst, pruned = 0.0, 0
    for first in (8,):
        ctx = context_voxels(first, first, origin, PRUNE["voxel_size"])
        keep = np.ones_like(ctx, bool)
        keep[:MEM] = algorithm1(ctx[:MEM].reshape(MEM, G, G), stride, PRUNE["prune_threshold"]).reshape(MEM, TPF)
        pruned += int((~keep).sum())
        # Compacted window start: exactly the kept memory tokens have cache slots.
        np.testing.assert_array_equal(log[first]["slots"][:MEM] >= 0, keep[:MEM])
        for upto in sorted({first, min(first + 3, turns - 1), min(first + 7, turns - 1)}):
            check_cache_validity(log[upto], keep)
            expected = reference_hidden(params, tokenizer, model_cfg, log, first, upto, keep)
            worst = max(worst, relative_error(log[upto]["hidden"], expected))
    assert pruned > 0 and worst < TOL, (pruned, worst)


def test_compacted_window_start_equals_the_full_length_chunk(tokenizer):
    """prefill_buckets=4 (kept tokens gathered into the shortest fixed chunk) == prefill_buckets=1 (the full
    chunk, pruned tokens masked in place): same actions and decision states, fewer slots. (Without pruning the
    short chunks are covered by test_agent.py's comparison with full recomputation.)"""
    model_cfg = model_with_layers(2)
    params = never_stop(host_init_params(model_cfg, 3, "float32", 0.1), tokenizer)
    options = dict(PRUNE, pruning="memory", prune_stride=4)
    _, short = run_agent(params, tokenizer, model_cfg, 10, **options)
    _, full = run_agent(params, tokenizer, model_cfg, 10, **{**options, "prefill_buckets": 1})
    for a, b in zip(short, full):
        assert a["actions"] == b["actions"]
        assert relative_error(a["hidden"], b["hidden"]) < TOL
    pruned = int((full[8]["slots"][:MEM] >= 0).sum() - (short[8]["slots"][:MEM] >= 0).sum())
    assert pruned > 0 and full[8]["length"] - short[8]["length"] == pruned


def test_all_pruning_invalidates_superseded_tokens_and_equals_removal(tokenizer):
    # One decoder layer: cached K/V depend only on each token's own embedding, so a cache whose superseded slots
    # were invalidated later must equal the full sequence without them (with more layers, the K/V of tokens
    # kept were computed while the now-pruned ones were visible, as in any KV-cache pruning).
    model_cfg = model_with_layers(1)
    params = never_stop(host_init_params(model_cfg, 2, "float32", 0.1), tokenizer)
    turns, stride = 10, 16  # one group over memory + window: new frames also prune memory tokens
    _, log = run_agent(params, tokenizer, model_cfg, turns, pruning="all", prune_stride=stride, **PRUNE)
    origin = geometry_for(0)[1][:3, 3]
    worst = 0.0
    for first in (0, 8):
        for upto in range(first, min(first + WIN, turns)):
            ctx = context_voxels(first, upto, origin, PRUNE["voxel_size"])
            keep = algorithm1(ctx.reshape(-1, G, G), stride, PRUNE["prune_threshold"]).reshape(ctx.shape)
            check_cache_validity(log[upto], keep)
            if upto in (first + 1, first + 3) or (first == 8 and upto == first):
                expected = reference_hidden(params, tokenizer, model_cfg, log, first, upto, keep)
                worst = max(worst, relative_error(log[upto]["hidden"], expected))
    assert worst < TOL, worst


def test_pruning_agent_no_recompiles_bounded_memory_and_store_thinning(tokenizer):
    from test_agent import count_compilations, state_bytes

    params = never_stop(host_init_params(CFG.model, 1, "float32", 0.1), tokenizer)
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=2, pruning="all", frame_store_capacity=16, **PRUNE)

    def act(state, t, rows=None):
        depth, pose = geometry_for(t)
        state, _ = agent.act(state, np.concatenate([frame_for(t)] * 2), np.stack([depth] * 2), np.stack([pose] * 2),
                             np.stack([K, K]), rows=rows)
        return state

    state = agent.reset([INSTRUCTION] * 2)
    for t in range(2):
        state = act(state, t)
    state = agent.reset_row(state, 1, INSTRUCTION)
    state = act(state, 2)
    sizes = []
    with count_compilations() as compiles:
        state = agent.reset([INSTRUCTION] * 2)
        for t in range(40):
            if t == 30:
                state = agent.reset_row(state, 0, INSTRUCTION)
            state = act(state, t, rows=np.array([True, t % 5 != 4]))
            if t in (10, 39):
                sizes.append(state_bytes(state))
    assert compiles == [], f"{len(compiles)} compilations after warm-up"
    assert sizes[0] == sizes[1]
    # Row 1 took turns 0..31 (every t with t % 5 != 4): 16 slots filled and halved after turns 15 and 30 ->
    # stride 4, 8 frames; logical slot i (physical slot store_map[i]) holds its turn 4i, whose frame is the
    # geometry of step t = turn + turn // 4.
    count, stride = int(state.store_count[1]), int(state.store_stride[1])
    assert stride == 4 and count == 8
    origin = geometry_for(0)[1][:3, 3]
    for i in range(count):
        turn = i * stride
        np.testing.assert_array_equal(np.asarray(state.store_voxels[1, int(state.store_map[1, i])]),
                                      voxels_for(turn + turn // 4, origin, PRUNE["voxel_size"]))
    assert not bool(state.cache.overflow.any())


def test_pruning_needs_geometry_and_valid_options(tokenizer):
    params = host_init_params(CFG.model, 0, "float32", 0.1)
    agent = StreamingAgent(CFG, params, tokenizer, batch_size=1, pruning="memory")
    state = agent.reset([INSTRUCTION])
    with pytest.raises(ValueError, match="agent.pruning='memory' needs depth, pose, intrinsics"):
        agent.act(state, frame_for(0))
    with pytest.raises(ValueError, match=r"pose must be \[1, 4, 4\]"):
        agent.act(state, frame_for(0), np.ones((1, S, S), np.float32), np.eye(3)[None], K[None])
    with pytest.raises(ValueError, match="agent.pruning must be one of"):
        StreamingAgent(CFG, params, tokenizer, batch_size=1, pruning="some")
    with pytest.raises(ValueError, match="agent.depth_reduce must be one of"):
        StreamingAgent(CFG, params, tokenizer, batch_size=1, depth_reduce="max")
    with pytest.raises(ValueError, match="agent.voxel_size must be > 0"):
        StreamingAgent(CFG, params, tokenizer, batch_size=1, pruning="all", prune_threshold=1.5)
