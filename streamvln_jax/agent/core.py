"""The streaming agent as pure functions of (params, state, inputs) -> (state, outputs).

StreamVLN's slow-fast context (REFERENCE Part I §0, §5.3-§5.6): a window of `window_turns` dialogue turns lives
in the KV cache (fast context); at every window start the row's cache is reset and re-prefilled with system +
instruction + `memory_frames` memory frames sampled uniformly from the whole past (slow context) + the current
frame. Every turn prefills the current frame and its text, then decodes up to 4 action tokens constrained to the
four action ids. Everything has static shapes; rows start windows and episodes independently.

`agent_step` is one turn for all B rows. The window-start prefill runs under `lax.cond` only when some row
needs it, at the shortest of a few fixed chunk lengths that holds its tokens (`lax.switch`; pruned tokens are
compacted away), so one executable serves every turn, on the host or inside a jitted `lax.scan` over an episode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.agent import pruning
from streamvln_jax.agent.prompts import NUM_PHRASES, PromptLayout
from streamvln_jax.config import AgentConfig, ModelConfig
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.llava import encode_frames, splice_visual
from streamvln_jax.model.qwen2 import cached_forward, embed_tokens
from streamvln_jax.text.dialogue import IMAGE_PLACEHOLDER, MEMORY_PLACEHOLDER

F32 = jnp.float32
PRUNING_MODES = ("none", "memory", "all")


@dataclasses.dataclass(frozen=True)
class AgentStatic:
    """Everything static about an agent: the hashable first argument of its jitted functions."""

    model: ModelConfig
    agent: AgentConfig
    layout: PromptLayout
    batch_size: int

    @property
    def tpf(self) -> int:
        return self.model.tokens_per_frame

    @property
    def memory_tokens(self) -> int:
        return self.agent.memory_frames * self.tpf

    @property
    def start_chunk(self) -> int:
        # Text budget with each placeholder counted once, plus the slots the two placeholders add.
        return self.layout.start_text + self.memory_tokens - 1 + self.tpf - 1

    @property
    def turn_chunk(self) -> int:
        return self.layout.turn_text + self.tpf - 1

    @property
    def grid(self) -> tuple[int, int]:
        g = self.model.pooled_grid
        return (g, g)

    @property
    def context_frames(self) -> int:
        """Frames a window's context can hold: the memory frames, then one streaming frame per turn."""
        return self.agent.memory_frames + self.agent.window_turns

    @property
    def window_tokens(self) -> int:
        """Most slots one window can use: start, later turns, and the decoded action tokens."""
        a = self.agent
        return self.start_chunk + (a.window_turns - 1) * self.turn_chunk + a.window_turns * a.actions_per_turn


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class AgentState:
    cache: kvc.KVCache
    next_pos: jax.Array  # [B] RoPE position of the next token of the window
    active: jax.Array  # [B] bool: an episode is running (reset and not stopped)
    turn: jax.Array  # [B] int32 turns taken in the episode
    steps: jax.Array  # [B] int32 actions emitted in the episode
    tail: jax.Array  # [B, tail] ids closing the previous reply, fed at the next turn
    seed: jax.Array  # [B] uint32 seeds of the observation-phrase draws
    start_ids: jax.Array  # [B, 2, P, start_text] window-start ids by (has_memory, phrase)
    start_len: jax.Array  # [B, 2, P]
    turn_ids: jax.Array  # [P, turn_text - tail] later-turn ids by phrase (shared by all rows)
    turn_len: jax.Array  # [P]
    store_tokens: jax.Array  # [B, C, tpf, D] visual tokens of stored turn frames
    store_count: jax.Array  # [B] frames stored
    store_stride: jax.Array  # [B] a frame is stored every `stride` turns (doubles when the store fills)
    # Voxel pruning (REFERENCE Part I §6); unused (-1) without pruning.
    store_voxels: jax.Array  # [B, C, tpf] int32 voxel id of each token of the stored frames (thinned alike)
    context_voxels: jax.Array  # [B, context_frames, tpf] int32 voxel ids of the window's memory + streaming frames
    context_slots: jax.Array  # [B, context_frames, tpf] int32 cache slot of each of those tokens (-1: none)
    origin: jax.Array  # [B, 3] float32 camera position at the episode's first turn (voxels are relative to it)


def init_state(st: AgentStatic, turn_ids: np.ndarray, turn_len: np.ndarray) -> AgentState:
    b, c, lay = st.batch_size, st.agent.frame_store_capacity, st.layout
    dtype = jnp.dtype(st.model.dtype)
    return AgentState(
        cache=kvc.init_cache(st.model, b, st.agent.cache_capacity),
        next_pos=jnp.zeros((b,), jnp.int32),
        active=jnp.zeros((b,), bool),
        turn=jnp.zeros((b,), jnp.int32),
        steps=jnp.zeros((b,), jnp.int32),
        tail=jnp.full((b, lay.tail), lay.pad, jnp.int32),
        seed=jnp.zeros((b,), jnp.uint32),
        start_ids=jnp.full((b, 2, NUM_PHRASES, lay.start_text), lay.pad, jnp.int32),
        start_len=jnp.zeros((b, 2, NUM_PHRASES), jnp.int32),
        turn_ids=jnp.asarray(turn_ids, jnp.int32),
        turn_len=jnp.asarray(turn_len, jnp.int32),
        store_tokens=jnp.zeros((b, c, st.tpf, st.model.llm.hidden_size), dtype),
        store_count=jnp.zeros((b,), jnp.int32),
        store_stride=jnp.ones((b,), jnp.int32),
        store_voxels=jnp.full((b, c, st.tpf), -1, jnp.int32),
        context_voxels=jnp.full((b, st.context_frames, st.tpf), -1, jnp.int32),
        context_slots=jnp.full((b, st.context_frames, st.tpf), -1, jnp.int32),
        origin=jnp.zeros((b, 3), F32),
    )


def reset_rows(st: AgentStatic, state: AgentState, rows: jax.Array, start_ids: jax.Array, start_len: jax.Array,
               seed: jax.Array) -> AgentState:
    """Start a new episode in the rows where rows [B] is True (others untouched)."""
    def pick(new, old):
        return jnp.where(rows.reshape(rows.shape + (1,) * (new.ndim - 1)), new, old)

    return dataclasses.replace(
        state,
        cache=kvc.reset_rows(state.cache, rows),
        next_pos=pick(jnp.zeros_like(state.next_pos), state.next_pos),
        active=state.active | rows,
        turn=pick(jnp.zeros_like(state.turn), state.turn),
        steps=pick(jnp.zeros_like(state.steps), state.steps),
        seed=pick(seed.astype(jnp.uint32), state.seed),
        start_ids=pick(start_ids, state.start_ids),
        start_len=pick(start_len, state.start_len),
        store_count=pick(jnp.zeros_like(state.store_count), state.store_count),
        store_stride=pick(jnp.ones_like(state.store_stride), state.store_stride),
    )


def draw_phrase(seed: jax.Array, turn: jax.Array) -> jax.Array:
    """Seeded observation-phrase index per row and turn (the official eval draws unseeded, §8.3)."""
    def one(s, t):
        return jax.random.randint(jax.random.fold_in(jax.random.key(s), t), (), 0, NUM_PHRASES)

    return jax.vmap(one)(seed, turn)


# ---------------------------------------------------------------------------------------------- frame store


def store_frame(st: AgentStatic, state: AgentState, tokens: jax.Array, voxels: jax.Array) -> AgentState:
    """Keep the current turn's visual tokens (and their voxel ids) when the turn is on the store's stride; a full
    store drops every other frame and doubles its stride, so memory stays bounded with uniform coverage."""
    cap = st.agent.frame_store_capacity
    b = st.batch_size
    write = state.active & (state.turn % state.store_stride == 0)
    slot = jnp.where(write, state.store_count, cap)  # out of range -> dropped
    rows = jnp.arange(b)
    store = state.store_tokens.at[rows, slot].set(tokens.astype(state.store_tokens.dtype), mode="drop")
    store_vox = state.store_voxels.at[rows, slot].set(voxels, mode="drop")
    count = state.store_count + write.astype(jnp.int32)
    full = count >= cap

    def halve(args):
        store, store_vox, count, stride = args

        def thin(x):  # slot i holds turn i*stride
            kept = jnp.concatenate([x[:, ::2], x[:, 1::2]], axis=1)
            return jnp.where(full.reshape((b,) + (1,) * (x.ndim - 1)), kept, x)

        return thin(store), thin(store_vox), jnp.where(full, cap // 2, count), jnp.where(full, stride * 2, stride)

    store, store_vox, count, stride = jax.lax.cond(full.any(), halve, lambda a: a,
                                                   (store, store_vox, count, state.store_stride))
    return dataclasses.replace(state, store_tokens=store, store_voxels=store_vox, store_count=count,
                               store_stride=stride)


def memory_slots(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames] store slots of the frames at steps 0, t0/M, ..., (M-1) t0/M of the window starting at
    step t0 (REFERENCE Part I §4.3, §5.6), t0 = turn * actions_per_turn; the nearest stored earlier frame is used
    once the store has thinned (exact for episodes shorter than capacity * actions_per_turn steps)."""
    a = st.agent
    t0 = state.turn * a.actions_per_turn
    step_stride = jnp.maximum(t0 // a.memory_frames, 1)
    steps = jnp.arange(a.memory_frames)[None, :] * step_stride[:, None]
    turns = steps // a.actions_per_turn
    return jnp.clip(turns // state.store_stride[:, None], 0, jnp.maximum(state.store_count - 1, 0)[:, None])


def memory_tokens(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames * tpf, D]: the memory frames' visual tokens."""
    frames = jnp.take_along_axis(state.store_tokens, memory_slots(st, state)[:, :, None, None], axis=1)
    return frames.reshape(st.batch_size, st.memory_tokens, -1)


def memory_voxels(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames, tpf] voxel ids of the memory frames; -1 (never kept) where the window has no memory."""
    vox = jnp.take_along_axis(state.store_voxels, memory_slots(st, state)[:, :, None], axis=1)
    return jnp.where((state.turn > 0)[:, None, None], vox, -1)


# ---------------------------------------------------------------------------------------------- pruning


def frame_voxels(st: AgentStatic, state: AgentState, depth, pose, intrinsics):
    """(voxel ids [B, tpf] of the current frames, origin [B, 3]). Voxels are taken relative to the camera position
    at the episode's first turn, so the packed ±2^9-cell range is centred on the episode."""
    a = st.agent
    if a.pruning == "none" or depth is None:
        return jnp.full((st.batch_size, st.tpf), -1, jnp.int32), state.origin
    pose = jnp.asarray(pose, F32)
    first = state.active & (state.turn == 0)
    origin = jnp.where(first[:, None], pose[:, :3, 3], state.origin)
    relative = pose.at[:, :3, 3].add(-origin)
    ids = pruning.token_voxel_ids(jnp.asarray(depth, F32), jnp.asarray(intrinsics, F32), relative, a.voxel_size,
                                  grid=st.grid, reduce=a.depth_reduce, max_depth=a.max_depth)
    return ids.reshape(st.batch_size, st.tpf), origin


def context_keep(st: AgentStatic, context_voxels: jax.Array) -> jax.Array:
    """bool [B, context_frames, tpf]: the tokens pruning keeps. "memory": Algorithm 1 over the memory frames
    only, streaming frames all kept; "all": Algorithm 1 over memory + the streaming frames that have arrived
    (frames yet to come are -1 and take no part). Frame index t is the position in the context, so stride K
    groups frames of the same stretch of the context (K = 8: memory apart from the window's frames)."""
    a = st.agent
    if a.pruning == "none":
        return jnp.ones(context_voxels.shape, bool)
    m = a.memory_frames
    vox = context_voxels if a.pruning == "all" else context_voxels[:, :m]
    grid = vox.reshape(vox.shape[:2] + st.grid)
    keep = jax.vmap(lambda v: pruning.voxel_prune_mask(v, a.prune_stride, a.prune_threshold))(grid)
    keep = keep.reshape(vox.shape)
    if a.pruning == "memory":
        keep = jnp.concatenate([keep, jnp.ones((st.batch_size, a.window_turns, st.tpf), bool)], axis=1)
    return keep


def chunk_keep(st: AgentStatic, keep: jax.Array, frame_index: jax.Array) -> jax.Array:
    """[B, memory_tokens + tpf] keep flags in the chunk's visual order: memory frames, then frame `frame_index`."""
    m = st.agent.memory_frames
    current = jnp.take_along_axis(keep, frame_index[:, None, None], axis=1)[:, 0]
    return jnp.concatenate([keep[:, :m].reshape(st.batch_size, -1), current], axis=1)


# ---------------------------------------------------------------------------------------------- prefill


def expand_placeholders(st: AgentStatic, text: jax.Array, text_len: jax.Array, out_len: int):
    """Expand placeholder ids into visual slots with static shapes.

    text [B, X] ids (MEMORY/IMAGE placeholders count 1), text_len [B]. Returns ids [B, out_len] (pad in visual
    and unused slots), visual_index [B, out_len] into concat(memory tokens, current frame tokens) (-1 for text),
    and the number of real slots [B]."""
    x = text.shape[1]
    in_use = jnp.arange(x)[None, :] < text_len[:, None]
    width = jnp.where(text == MEMORY_PLACEHOLDER, st.memory_tokens, jnp.where(text == IMAGE_PLACEHOLDER, st.tpf, 1))
    width = jnp.where(in_use, width, 0)
    ends = jnp.cumsum(width, axis=1)
    slot = jnp.arange(out_len)
    src = jnp.clip(jax.vmap(lambda e: jnp.searchsorted(e, slot, side="right"))(ends), 0, x - 1)
    sub = slot[None, :] - jnp.take_along_axis(ends - width, src, axis=1)
    tok = jnp.take_along_axis(text, src, axis=1)
    count = ends[:, -1]
    real = slot[None, :] < count[:, None]
    vidx = jnp.where(tok == MEMORY_PLACEHOLDER, sub, jnp.where(tok == IMAGE_PLACEHOLDER, st.memory_tokens + sub, -1))
    vidx = jnp.where(real, vidx, -1)
    ids = jnp.where(real & (tok >= 0), tok, st.layout.pad)
    return ids, vidx, count


def action_logits(st: AgentStatic, params: dict, hidden: jax.Array) -> jax.Array:
    """float32 logits of the four action tokens only: hidden [..., D] -> [..., 4]."""
    head = params["llm"]["lm_head"][:, jnp.asarray(st.layout.action_ids)]
    return jnp.einsum("...d,dv->...v", hidden, head.astype(hidden.dtype), preferred_element_type=F32)


def visual_slots(st: AgentStatic, vidx: jax.Array, base: jax.Array, num_visual: int) -> jax.Array:
    """[B, num_visual] cache slot of each visual token of a chunk written from slot `base` [B] (-1: not in it)."""
    b, t = vidx.shape
    where = jnp.where(vidx >= 0, vidx, num_visual)  # text -> out of range, dropped
    slot = base[:, None] + jnp.arange(t, dtype=jnp.int32)[None, :]
    return jnp.full((b, num_visual), -1, jnp.int32).at[jnp.arange(b)[:, None], where].set(slot, mode="drop")


def chunk_lengths(st: AgentStatic, out_len: int) -> tuple[int, ...]:
    """The fixed lengths a window-start chunk may run at: the text and current frame, plus 1/n, 2/n, ..., n/n of
    the memory slots (n = agent.prefill_buckets; 1 = always the full length)."""
    n, mem = st.agent.prefill_buckets, st.memory_tokens
    return tuple(out_len - mem + -(-k * mem // n) for k in range(1, n + 1))


def prefill(st: AgentStatic, params: dict, cache: kvc.KVCache, next_pos: jax.Array, text: jax.Array,
            text_len: jax.Array, visual: jax.Array, out_len: int, visual_keep: jax.Array | None = None,
            lengths: tuple[int, ...] | None = None):
    """Prefill a chunk for the rows with text_len > 0. Returns (cache, next_pos, hidden state at the last token,
    cache slot of each visual token [B, visual] (-1: pruned or absent)).

    visual_keep [B, M] (optional) masks visual tokens: a pruned token is never attended to, exactly as if
    removed with the positions of the rest kept (DESIGN principle 5). With several `lengths`, the kept tokens are
    gathered to the front with their own RoPE positions and the chunk runs at the shortest of those static lengths
    that holds every row (one `lax.switch` branch per length), so pruned and absent tokens cost neither compute
    nor slots; otherwise a pruned token keeps its slot, masked."""
    ids, vidx, count = expand_placeholders(st, text, text_len, out_len)
    embeds = splice_visual(embed_tokens(st.model, params, ids), visual, vidx)
    positions = next_pos[:, None] + jnp.arange(out_len, dtype=jnp.int32)[None, :]
    real = jnp.arange(out_len)[None, :] < count[:, None]
    if visual_keep is not None:
        kept = jnp.take_along_axis(visual_keep, jnp.maximum(vidx, 0), axis=1)
        real = real & jnp.where(vidx >= 0, kept, True)
    lengths = lengths or (out_len,)
    compact = len(lengths) > 1
    if compact:
        order = jnp.argsort(~real, axis=1, stable=True)  # kept tokens first, in sequence order
        embeds = jnp.take_along_axis(embeds, order[:, :, None], axis=1)
        positions, real, vidx = (jnp.take_along_axis(x, order, axis=1) for x in (positions, real, vidx))
        vidx = jnp.where(real, vidx, -1)
    written = real.sum(axis=1).astype(jnp.int32) if compact else count  # slots each row advances

    def run(n):
        def go(cache):
            hidden, cache = cached_forward(st.model, params, cache, embeds[:, :n], positions[:, :n], real[:, :n],
                                           written)
            return cache, jnp.take_along_axis(hidden, jnp.maximum(written - 1, 0)[:, None, None], axis=1)[:, 0]
        return go

    slots = visual_slots(st, vidx, cache.length, visual.shape[1])
    branch = jnp.searchsorted(jnp.asarray(lengths), written.max())
    cache, last = jax.lax.switch(jnp.minimum(branch, len(lengths) - 1), [run(n) for n in lengths], cache)
    return cache, next_pos + count, last, slots


def window_start(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
                 frame: jax.Array, frame_vox: jax.Array):
    """Reset the rows' caches and prefill system + instruction + memory + the current frame, at the shortest
    fixed chunk length that holds it (`chunk_lengths`). With pruning, the context's voxel map restarts as
    [memory frames, current frame, nothing yet] and its pruned tokens are left out.
    Returns (cache, next_pos, last hidden, context_voxels, context_slots)."""
    m, w, tpf, b = st.agent.memory_frames, st.agent.window_turns, st.tpf, st.batch_size
    cache = kvc.reset_rows(state.cache, rows)
    next_pos = jnp.where(rows, 0, state.next_pos)
    has_memory = (state.turn > 0).astype(jnp.int32)
    rb = jnp.arange(b)
    text = state.start_ids[rb, has_memory, phrase]
    text_len = jnp.where(rows, state.start_len[rb, has_memory, phrase], 0)
    visual = jnp.concatenate([memory_tokens(st, state), frame.astype(state.store_tokens.dtype)], axis=1)
    lengths = chunk_lengths(st, st.start_chunk)
    if st.agent.pruning == "none":
        cache, next_pos, last, _ = prefill(st, params, cache, next_pos, text, text_len, visual, st.start_chunk,
                                           lengths=lengths)
        return cache, next_pos, last, state.context_voxels, state.context_slots
    empty = jnp.full((b, w - 1, tpf), -1, jnp.int32)
    ctx_vox = jnp.concatenate([memory_voxels(st, state), frame_vox[:, None], empty], axis=1)
    ctx_vox = jnp.where(rows[:, None, None], ctx_vox, state.context_voxels)
    keep = context_keep(st, ctx_vox)
    cache, next_pos, last, vslots = prefill(st, params, cache, next_pos, text, text_len, visual, st.start_chunk,
                                            chunk_keep(st, keep, jnp.full((b,), m, jnp.int32)), lengths)
    ctx_slots = jnp.concatenate([vslots[:, :st.memory_tokens].reshape(b, m, tpf), vslots[:, None, st.memory_tokens:],
                                 empty], axis=1)
    ctx_slots = jnp.where(rows[:, None, None], ctx_slots, state.context_slots)
    return cache, next_pos, last, ctx_vox, ctx_slots


def invalidate_pruned(st: AgentStatic, cache: kvc.KVCache, rows: jax.Array, keep: jax.Array,
                      context_slots: jax.Array) -> kvc.KVCache:
    """Invalidate the cache slots of the context tokens that pruning no longer keeps, in the given rows."""
    b = st.batch_size
    slots = context_slots.reshape(b, -1)
    where = jnp.where((slots >= 0) & rows[:, None], slots, cache.capacity)  # others -> out of range, dropped
    drop = jnp.zeros((b, cache.capacity), bool).at[jnp.arange(b)[:, None], where].set(~keep.reshape(b, -1),
                                                                                         mode="drop")
    return kvc.invalidate(cache, drop)


def later_turn(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
               frame: jax.Array, frame_vox: jax.Array):
    """Prefill the closing tail of the last reply, the turn prompt and the current frame. With pruning="all", the
    new frame joins the context's voxel map first and the older duplicates it supersedes are invalidated in the
    cache (REFERENCE Part I §6, Prune-All). Returns like `window_start`."""
    b = st.batch_size
    text = jnp.concatenate([state.tail, state.turn_ids[phrase]], axis=1)
    text_len = jnp.where(rows, st.layout.tail + state.turn_len[phrase], 0)
    visual = jnp.concatenate([jnp.zeros((b, st.memory_tokens, frame.shape[-1]), frame.dtype), frame], axis=1)
    if st.agent.pruning == "none":
        cache, next_pos, last, _ = prefill(st, params, state.cache, state.next_pos, text, text_len, visual,
                                           st.turn_chunk)
        return cache, next_pos, last, state.context_voxels, state.context_slots
    rb = jnp.arange(b)
    index = st.agent.memory_frames + state.turn % st.agent.window_turns
    ctx_vox = state.context_voxels.at[rb, index].set(
        jnp.where(rows[:, None], frame_vox, state.context_voxels[rb, index]))
    keep = context_keep(st, ctx_vox)
    cache = state.cache
    if st.agent.pruning == "all":
        cache = invalidate_pruned(st, cache, rows, keep, state.context_slots)
    cache, next_pos, last, vslots = prefill(st, params, cache, state.next_pos, text, text_len, visual,
                                            st.turn_chunk, chunk_keep(st, keep, index))
    ctx_slots = state.context_slots.at[rb, index].set(
        jnp.where(rows[:, None], vslots[:, st.memory_tokens:], state.context_slots[rb, index]))
    return cache, next_pos, last, ctx_vox, ctx_slots


# ---------------------------------------------------------------------------------------------- decode


def repetition_penalty(logits: jax.Array, generated: jax.Array, penalty: float) -> jax.Array:
    """HF's RepetitionPenaltyLogitsProcessor on the tokens generated in this call (REFERENCE Part I §5.5)."""
    if penalty == 1.0:
        return logits
    penalised = jnp.where(logits > 0, logits / penalty, logits * penalty)
    return jnp.where(generated, penalised, logits)


def decode_actions(st: AgentStatic, params: dict, cache: kvc.KVCache, next_pos: jax.Array, hidden: jax.Array,
                   running: jax.Array):
    """Greedy decoding of up to `actions_per_turn` action tokens from the prompt's last hidden state [B, D]; a row
    stops at STOP (later entries -1).

    Returns (actions [B, A] int32, cache, next_pos, and per decision the hidden state [B, A, D] and the action
    logits [B, A, 4])."""
    action_ids = jnp.asarray(st.layout.action_ids, jnp.int32)
    penalty = st.agent.repetition_penalty

    def choose(logits, generated, alive):
        action = jnp.argmax(repetition_penalty(logits, generated, penalty), axis=-1).astype(jnp.int32)
        return jnp.where(alive, action, -1)

    def feed(carry, _):
        cache, next_pos, hidden, alive, generated = carry
        logits = action_logits(st, params, hidden)
        action = choose(logits, generated, alive)
        generated = generated | (jax.nn.one_hot(action, 4, dtype=bool) & alive[:, None])
        alive = alive & (action != 0)
        token = action_ids[jnp.maximum(action, 0)][:, None]
        embeds = embed_tokens(st.model, params, token)
        new_hidden, cache = cached_forward(st.model, params, cache, embeds, next_pos[:, None], alive[:, None],
                                           alive.astype(jnp.int32))
        return (cache, next_pos + alive, new_hidden[:, 0], alive, generated), (action, hidden, logits)

    generated = jnp.zeros((st.batch_size, 4), bool)
    carry = (cache, next_pos, hidden, running, generated)
    (cache, next_pos, hidden, alive, generated), (actions, hiddens, logits) = jax.lax.scan(
        feed, carry, None, length=st.agent.actions_per_turn - 1)
    last_logits = action_logits(st, params, hidden)
    last = choose(last_logits, generated, alive)
    actions = jnp.concatenate([actions.T, last[:, None]], axis=1)
    hiddens = jnp.concatenate([jnp.moveaxis(hiddens, 0, 1), hidden[:, None]], axis=1)
    logits = jnp.concatenate([jnp.moveaxis(logits, 0, 1), last_logits[:, None]], axis=1)
    return actions, cache, next_pos, hiddens, logits


# ---------------------------------------------------------------------------------------------- one turn


def agent_step(st: AgentStatic, params: dict, state: AgentState, pixels: jax.Array,
               step_rows: jax.Array | None = None, depth: jax.Array | None = None, pose: jax.Array | None = None,
               intrinsics: jax.Array | None = None):
    """One turn for every row (or only the rows where step_rows [B] is True; the others keep their state, as
    a server needs when only some sessions sent a frame). pixels uint8 [B, S, S, 3] already resized
    (REFERENCE Part I §1.2). With agent.pruning != "none", depth [B, H, W] float32 metres (planar z-depth),
    pose [B, 4, 4] camera-to-world (OpenCV camera axes) and intrinsics [B, 4, 4] of that depth image are required.

    Returns (state, actions int32 [B, A] with -1 after STOP and for rows not stepped, aux dict)."""
    lay, a = st.layout, st.agent
    if a.pruning not in PRUNING_MODES:
        raise ValueError(f"agent.pruning must be one of {PRUNING_MODES}, got {a.pruning!r}")
    if a.pruning != "none" and (depth is None or pose is None or intrinsics is None):
        raise ValueError(f"agent.pruning={a.pruning!r} needs depth, pose and intrinsics every turn")
    idle = jnp.zeros_like(state.active) if step_rows is None else state.active & ~step_rows
    state = dataclasses.replace(state, active=state.active & ~idle)
    x = pixels.astype(F32) / 255.0
    frame = encode_frames(st.model, params, (x - 0.5) / 0.5)
    frame_vox, origin = frame_voxels(st, state, depth, pose, intrinsics)
    state = store_frame(st, dataclasses.replace(state, origin=origin), frame, frame_vox)
    phrase = draw_phrase(state.seed, state.turn)
    starts = state.active & (state.turn % a.window_turns == 0)
    turns = state.active & ~starts

    def skip(_):
        zeros = jnp.zeros((st.batch_size, st.model.llm.hidden_size), frame.dtype)
        return state.cache, state.next_pos, zeros, state.context_voxels, state.context_slots

    cache, next_pos, hidden_start, ctx_vox, ctx_slots = jax.lax.cond(
        starts.any(), lambda _: window_start(st, params, state, starts, phrase, frame, frame_vox), skip, None)
    state_mid = dataclasses.replace(state, cache=cache, next_pos=next_pos, context_voxels=ctx_vox,
                                    context_slots=ctx_slots)
    cache, next_pos, hidden_turn, ctx_vox, ctx_slots = jax.lax.cond(
        turns.any(), lambda _: later_turn(st, params, state_mid, turns, phrase, frame, frame_vox),
        lambda _: (cache, next_pos, hidden_start, ctx_vox, ctx_slots), None)
    state = dataclasses.replace(state, context_voxels=ctx_vox, context_slots=ctx_slots)
    hidden = jnp.where(starts[:, None], hidden_start, hidden_turn)
    actions, cache, next_pos, hiddens, logits = decode_actions(st, params, cache, next_pos, hidden, state.active)

    stopped = (actions == 0).any(axis=1)
    ids = jnp.asarray(lay.action_ids, jnp.int32)
    closing = [ids[jnp.maximum(actions[:, -1], 0)], jnp.full_like(actions[:, 0], lay.im_end)]
    if lay.tail == 3:
        closing.append(jnp.full_like(actions[:, 0], lay.newline))  # training format: "<|im_end|>\n"
    state = dataclasses.replace(
        state, cache=cache, next_pos=next_pos,
        active=(state.active & ~stopped) | idle,
        turn=state.turn + state.active.astype(jnp.int32),
        steps=state.steps + (actions >= 0).sum(axis=1).astype(jnp.int32),
        tail=jnp.where(state.active[:, None], jnp.stack(closing, axis=1), state.tail),
    )
    aux = {"phrase": phrase, "window_start": starts, "hidden": hiddens, "action_logits": logits,
           "overflow": cache.overflow}
    return state, actions, aux
