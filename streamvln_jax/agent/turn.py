"""One agent turn for all B rows, as pieces that take and return named structures.

    agent_step(st, params, state, pixels, ...) -> (state, actions [B, A], aux)
      encode the frame, store it (agent.context.store_frame), draw the observation phrase, then
      window_start(...) -> Prefilled   under lax.cond, only when some row starts a window:
                                       reset those rows' caches, prefill system + instruction + memory + frame
      later_turn(...)   -> Prefilled   under lax.cond, only when some row continues its window:
                                       prefill the previous reply's tail, the turn prompt and the frame
      decode_actions(...) -> Decoded   greedy decoding of up to `actions_per_turn` action tokens

Both prefills go through `prefill(...) -> Chunk`, which expands the prompt's placeholders into visual slots with
static shapes and writes the chunk into the cache with `cached_forward`. A `Prefilled` carries the rewritten
`Window` (cache, next_pos, context map) plus the hidden state at the prompt's last token, so the two conds and
the decoder hand the window on without touching the rest of the state. The window-start chunk runs at the
shortest of a few fixed lengths that holds its tokens (pruned tokens compacted away; the length branches inside
each layer, on small arrays, never on the cache), or, when rows x tokens is large, as static sub-chunk passes in
a while loop (`sub_chunk`); so one executable serves every turn, on the host or inside a jitted `lax.scan` over
an episode.

Memory: the KV cache and the frame store are written in place (the cache is carried through the layer scan
and the prefill passes, the store thins through a slot map, the conds pass the cache through untouched);
tools/aot_memory.py prints XLA's memory analysis of the compiled turn (docs/benchmarks_agent.md).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from streamvln_jax.agent.context import (chunk_keep, context_keep, frame_voxels, invalidate_pruned, memory_tokens,
                                         memory_voxels, store_frame)
from streamvln_jax.agent.state import F32, AgentState, AgentStatic, Window, draw_phrase
from streamvln_jax.config import PRUNING_MODES
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.llava import encode_frames, splice_visual
from streamvln_jax.model.qwen2 import cached_forward, embed_tokens
from streamvln_jax.text.dialogue import IMAGE_PLACEHOLDER, MEMORY_PLACEHOLDER


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Chunk:
    """What `prefill` leaves: the cache with the chunk written, the next RoPE position, the hidden state at each
    row's last written token [B, D], the cache slot of each visual token of the chunk [B, M] (-1: none), and
    tokens int32 [2]: (computed: rows x the static length of each pass that ran, needed: real kept tokens)."""

    cache: kvc.KVCache
    next_pos: jax.Array
    last: jax.Array
    visual_slots: jax.Array
    tokens: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Prefilled:
    """A turn's prompt prefilled: the rewritten window, the hidden state at the prompt's last token [B, D] and
    the prefill's (computed, needed) token counts [2] (`Chunk.tokens`)."""

    window: Window
    last: jax.Array
    tokens: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Decoded:
    """Greedy decoding's result: actions [B, A] int32 (-1 after STOP), the cache and next_pos after feeding them,
    and per decision the hidden state [B, A, D] and the action logits [B, A, 4]."""

    actions: jax.Array
    cache: kvc.KVCache
    next_pos: jax.Array
    hidden: jax.Array
    logits: jax.Array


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


def slot_buckets(st: AgentStatic) -> tuple[int, ...]:
    """The cache prefixes attention may run over: 1/n, 2/n, ..., n/n of the capacity (n = agent.slot_buckets), so
    a turn early in a window does not attend over the empty rest of the cache."""
    cap, n = st.agent.cache_capacity, st.agent.slot_buckets
    return tuple(sorted({-(-k * cap // n) for k in range(1, n + 1)}))


def chunk_lengths(st: AgentStatic, out_len: int) -> tuple[int, ...]:
    """The fixed lengths a window-start chunk may run at: the text and current frame, plus 1/n, 2/n, ..., n/n of
    the memory slots (n = agent.prefill_buckets; 1 = always the full length)."""
    n, mem = st.agent.prefill_buckets, st.memory_tokens
    return tuple(out_len - mem + -(-k * mem // n) for k in range(1, n + 1))


PREFILL_TOKENS = 8192  # rows x tokens one pass of a prefill computes at most (bounds its activations)


def sub_chunk(st: AgentStatic, out_len: int) -> int:
    """Tokens per pass of a prefill of out_len tokens: all of them while B * out_len <= PREFILL_TOKENS (one pass,
    fewest weight reads), else PREFILL_TOKENS // B (at least 16): a batch-32 window start then holds activations
    for 256 tokens per row at a time instead of ~2,100."""
    return min(out_len, max(16, PREFILL_TOKENS // st.batch_size))


def prefill(st: AgentStatic, params: dict, cache: kvc.KVCache, next_pos: jax.Array, text: jax.Array,
            text_len: jax.Array, visual: jax.Array, out_len: int, visual_keep: jax.Array | None = None,
            lengths: tuple[int, ...] | None = None, compact: bool | None = None) -> Chunk:
    """Prefill a chunk for the rows with text_len > 0.

    visual_keep [B, M] (optional) masks visual tokens: a pruned token is never attended to, exactly as if
    removed with the positions of the rest kept (the cache masks by position and validity only). The chunk runs
    at the shortest of the static `lengths` that holds every row; with `compact` (default: several lengths) the
    kept tokens are first gathered to the front with their own RoPE positions, so pruned and absent tokens cost
    neither compute nor slots; otherwise a pruned token keeps its slot, masked.

    When the chunk is too big for one pass (`sub_chunk`), it runs as consecutive sub-chunks of static length in
    a while loop, as many as the longest row needs (this also skips pruned and absent tokens); each sub-chunk is
    written into the cache (carried, updated in place) and attends to the ones before it there."""
    ids, vidx, count = expand_placeholders(st, text, text_len, out_len)
    positions = next_pos[:, None] + jnp.arange(out_len, dtype=jnp.int32)[None, :]
    real = jnp.arange(out_len)[None, :] < count[:, None]
    if visual_keep is not None:
        kept = jnp.take_along_axis(visual_keep, jnp.maximum(vidx, 0), axis=1)
        real = real & jnp.where(vidx >= 0, kept, True)
    lengths = lengths or (out_len,)
    compact = len(lengths) > 1 if compact is None else compact
    c = sub_chunk(st, out_len)
    if c == out_len:  # one pass: splice all embeddings at once
        embeds = splice_visual(embed_tokens(st.model, params, ids), visual, vidx)
    if compact:
        order = jnp.argsort(~real, axis=1, stable=True)  # kept tokens first, in sequence order
        if c == out_len:
            embeds = jnp.take_along_axis(embeds, order[:, :, None], axis=1)
        positions, real, vidx, ids = (jnp.take_along_axis(x, order, axis=1) for x in (positions, real, vidx, ids))
        vidx = jnp.where(real, vidx, -1)
    written = real.sum(axis=1).astype(jnp.int32) if compact else count  # slots each row advances

    slots = visual_slots(st, vidx, cache.length, visual.shape[1])
    b = st.batch_size
    if c == out_len:
        branch = jnp.minimum(jnp.searchsorted(jnp.asarray(lengths), written.max()), len(lengths) - 1)
        hidden, cache = cached_forward(st.model, params, cache, embeds, positions, real, written, lengths, branch,
                                       slot_buckets(st), keep=jnp.maximum(written - 1, 0))
        last = hidden[:, 0]
        computed = b * jnp.asarray(lengths, jnp.int32)[branch]
    else:
        cache, last, passes = _prefill_in_passes(st, params, cache, ids, vidx, visual, positions, real, written, c)
        computed = b * c * passes
    tokens = jnp.stack([computed, real.sum()]).astype(jnp.int32)
    return Chunk(cache=cache, next_pos=next_pos + count, last=last, visual_slots=slots, tokens=tokens)


def _prefill_in_passes(st: AgentStatic, params: dict, cache: kvc.KVCache, ids, vidx, visual, positions, real,
                       written, c: int):
    """`prefill`'s chunk as ceil(max(written) / c) passes of c tokens. Returns (cache, last hidden [B, D], the
    number of passes run)."""
    b, t = ids.shape
    n = -(-t // c)

    def pad(x, value):
        return jnp.pad(x, ((0, 0), (0, n * c - t)), constant_values=value)

    ids, vidx, positions, real = pad(ids, st.layout.pad), pad(vidx, -1), pad(positions, 0), pad(real, False)

    def one(j, carry):
        cache, last = carry
        part = lambda x: jax.lax.dynamic_slice_in_dim(x, j * c, c, axis=1)  # noqa: E731
        embeds = splice_visual(embed_tokens(st.model, params, part(ids)), visual, part(vidx))
        counts = jnp.clip(written - j * c, 0, c)
        index = written - 1 - j * c  # each row's last written token, if it is in this pass
        here = (index >= 0) & (index < c)
        hidden, cache = cached_forward(st.model, params, cache, embeds, part(positions), part(real), counts,
                                       keep=jnp.clip(index, 0, c - 1))
        return cache, jnp.where(here[:, None], hidden[:, 0], last)

    last = jnp.zeros((b, st.model.llm.hidden_size), jnp.dtype(st.model.dtype))
    passes = -(-written.max() // c)
    cache, last = jax.lax.fori_loop(0, passes, one, (cache, last))
    return cache, last, passes


def instruction_prefix_len(state: AgentState) -> jax.Array:
    """[B] int32: the leading ids every window-start variant of the row shares (system + instruction prompt,
    `prompts.instruction_prefix`; no placeholder), at most the shortest variant's length minus one."""
    ids = state.start_ids
    same = (ids == ids[:, :1, :1]).all(axis=(1, 2)) & (ids[:, 0, 0] >= 0)
    lead = jnp.cumprod(same, axis=1).sum(axis=1)
    return jnp.clip(lead, 0, state.start_len.min(axis=(1, 2)) - 1).astype(jnp.int32)


def window_start_text(st: AgentStatic, state: AgentState, rows: jax.Array, has_memory: jax.Array, phrase: jax.Array):
    """(text [B, start_text], text_len [B], kept prefix [B]) of the rows' window starts. With
    agent.reuse_instruction_prefix a row that starts a later window keeps its instruction prefix in the cache
    (the same ids at the same positions as in its first window) and its text starts after it."""
    rb = jnp.arange(st.batch_size)
    full = state.start_ids[rb, has_memory, phrase]
    x = full.shape[1]
    reuse = rows & (has_memory > 0) if st.agent.reuse_instruction_prefix else jnp.zeros_like(rows)
    prefix = jnp.where(reuse, instruction_prefix_len(state), 0)
    at = prefix[:, None] + jnp.arange(x)[None, :]
    text = jnp.where(at < x, jnp.take_along_axis(full, jnp.minimum(at, x - 1), axis=1), st.layout.pad)
    return text, jnp.where(rows, state.start_len[rb, has_memory, phrase] - prefix, 0), prefix


def start_lengths(st: AgentStatic) -> tuple[int, ...]:
    """The window-start chunk's static lengths: `chunk_lengths` of the whole start and, with prefix reuse, of
    the start after the prefix (shorter: the saved tokens are not computed)."""
    lengths = set(chunk_lengths(st, st.start_chunk))
    if st.agent.reuse_instruction_prefix:
        lengths |= set(chunk_lengths(st, st.suffix_chunk))
    return tuple(sorted(lengths))


def window_start(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
                 frame: jax.Array, frame_vox: jax.Array) -> Prefilled:
    """Reset the rows' caches (to their instruction prefix, `window_start_text`) and prefill system + instruction +
    memory + the current frame (what follows the prefix), at the shortest fixed chunk length that holds it
    (`start_lengths`). With pruning, the context's voxel map restarts as [memory frames, current frame, nothing
    yet] and its pruned tokens are left out."""
    m, w, tpf, b = st.agent.memory_frames, st.agent.window_turns, st.tpf, st.batch_size
    has_memory = (state.turn > 0).astype(jnp.int32)
    text, text_len, prefix = window_start_text(st, state, rows, has_memory, phrase)
    cache = kvc.truncate_rows(state.cache, rows, prefix)
    next_pos = jnp.where(rows, prefix, state.next_pos)
    # needed tokens exclude the prefix of every later window start, reused or not (comparable counts)
    unsaved = jnp.where(rows & (has_memory > 0), instruction_prefix_len(state), 0).sum() - prefix.sum()
    visual = jnp.concatenate([memory_tokens(st, state), frame.astype(state.store_tokens.dtype)], axis=1)
    lengths = start_lengths(st)
    compact = st.agent.prefill_buckets > 1  # prefill_buckets=1: pruned tokens stay in their slots, masked

    def done(chunk: Chunk, window: Window) -> Prefilled:
        return Prefilled(window, chunk.last, chunk.tokens - jnp.stack([0, unsaved]).astype(jnp.int32))

    if st.agent.pruning == "none":
        chunk = prefill(st, params, cache, next_pos, text, text_len, visual, st.start_chunk, lengths=lengths,
                        compact=compact)
        return done(chunk, Window(chunk.cache, chunk.next_pos, state.context_voxels, state.context_slots))
    empty = jnp.full((b, w - 1, tpf), -1, jnp.int32)
    ctx_vox = jnp.concatenate([memory_voxels(st, state), frame_vox[:, None], empty], axis=1)
    ctx_vox = jnp.where(rows[:, None, None], ctx_vox, state.context_voxels)
    keep = context_keep(st, ctx_vox)
    chunk = prefill(st, params, cache, next_pos, text, text_len, visual, st.start_chunk,
                    chunk_keep(st, keep, jnp.full((b,), m, jnp.int32)), lengths, compact)
    vslots = chunk.visual_slots
    ctx_slots = jnp.concatenate([vslots[:, :st.memory_tokens].reshape(b, m, tpf), vslots[:, None, st.memory_tokens:],
                                 empty], axis=1)
    ctx_slots = jnp.where(rows[:, None, None], ctx_slots, state.context_slots)
    return done(chunk, Window(chunk.cache, chunk.next_pos, ctx_vox, ctx_slots))


def later_turn(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
               frame: jax.Array, frame_vox: jax.Array) -> Prefilled:
    """Prefill the closing tail of the last reply, the turn prompt and the current frame. With pruning="all", the
    new frame joins the context's voxel map first and the older duplicates it supersedes are invalidated in the
    cache (Prune-All; docs/streamvln_facts.md, "Voxel pruning")."""
    b = st.batch_size
    text = jnp.concatenate([state.tail, state.turn_ids[phrase]], axis=1)
    text_len = jnp.where(rows, st.layout.tail + state.turn_len[phrase], 0)
    visual = jnp.concatenate([jnp.zeros((b, st.memory_tokens, frame.shape[-1]), frame.dtype), frame], axis=1)
    if st.agent.pruning == "none":
        chunk = prefill(st, params, state.cache, state.next_pos, text, text_len, visual, st.turn_chunk)
        return Prefilled(Window(chunk.cache, chunk.next_pos, state.context_voxels, state.context_slots), chunk.last,
                         chunk.tokens)
    rb = jnp.arange(b)
    index = st.agent.memory_frames + state.turn % st.agent.window_turns
    ctx_vox = state.context_voxels.at[rb, index].set(
        jnp.where(rows[:, None], frame_vox, state.context_voxels[rb, index]))
    keep = context_keep(st, ctx_vox)
    cache = state.cache
    if st.agent.pruning == "all":
        cache = invalidate_pruned(st, cache, rows, keep, state.context_slots)
    chunk = prefill(st, params, cache, state.next_pos, text, text_len, visual, st.turn_chunk,
                    chunk_keep(st, keep, index))
    ctx_slots = state.context_slots.at[rb, index].set(
        jnp.where(rows[:, None], chunk.visual_slots[:, st.memory_tokens:], state.context_slots[rb, index]))
    return Prefilled(Window(chunk.cache, chunk.next_pos, ctx_vox, ctx_slots), chunk.last, chunk.tokens)


# ---------------------------------------------------------------------------------------------- decode


def repetition_penalty(logits: jax.Array, generated: jax.Array, penalty: float) -> jax.Array:
    """HF's RepetitionPenaltyLogitsProcessor on the tokens generated in this call (docs/streamvln_facts.md,
    "Decoding")."""
    if penalty == 1.0:
        return logits
    penalised = jnp.where(logits > 0, logits / penalty, logits * penalty)
    return jnp.where(generated, penalised, logits)


def decode_actions(st: AgentStatic, params: dict, cache: kvc.KVCache, next_pos: jax.Array, hidden: jax.Array,
                   running: jax.Array) -> Decoded:
    """Greedy decoding of up to `actions_per_turn` action tokens from the prompt's last hidden state [B, D]; a row
    stops at STOP (later entries -1)."""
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
                                           alive.astype(jnp.int32), slot_buckets=slot_buckets(st))
        return (cache, next_pos + alive, new_hidden[:, 0], alive, generated), (action, hidden, logits)

    generated = jnp.zeros((st.batch_size, 4), bool)
    carry = (cache, next_pos, hidden, running, generated)
    (cache, next_pos, hidden, alive, generated), (actions, hiddens, logits) = jax.lax.scan(
        feed, carry, None, length=st.agent.actions_per_turn - 1)
    last_logits = action_logits(st, params, hidden)
    last = choose(last_logits, generated, alive)
    return Decoded(actions=jnp.concatenate([actions.T, last[:, None]], axis=1), cache=cache, next_pos=next_pos,
                   hidden=jnp.concatenate([jnp.moveaxis(hiddens, 0, 1), hidden[:, None]], axis=1),
                   logits=jnp.concatenate([jnp.moveaxis(logits, 0, 1), last_logits[:, None]], axis=1))


# ---------------------------------------------------------------------------------------------- one turn


def agent_step(st: AgentStatic, params: dict, state: AgentState, pixels: jax.Array,
               step_rows: jax.Array | None = None, depth: jax.Array | None = None, pose: jax.Array | None = None,
               intrinsics: jax.Array | None = None, start_fn=None):
    """One turn for every row (or only the rows where step_rows [B] is True; the others keep their state, as
    a server needs when only some sessions sent a frame). start_fn replaces `window_start` (same arguments and
    result; agent.lanes passes its lane version). pixels uint8 [B, S, S, 3] already resized
    (docs/streamvln_facts.md, "Image preprocessing"). With agent.pruning != "none", depth [B, H, W] float32
    metres (planar z-depth), pose [B, 4, 4] camera-to-world (OpenCV camera axes) and intrinsics [B, 4, 4] of
    that depth image are required.

    Returns (state, actions int32 [B, A] with -1 after STOP and for rows not stepped, aux dict)."""
    lay, a = st.layout, st.agent
    if a.pruning not in PRUNING_MODES:
        raise ValueError(f"agent.pruning must be one of {PRUNING_MODES}, got {a.pruning!r}")
    if a.pruning != "none" and (depth is None or pose is None or intrinsics is None):
        raise ValueError(f"agent.pruning={a.pruning!r} needs depth, pose and intrinsics every turn")
    idle = jnp.zeros_like(state.active) if step_rows is None else state.active & ~step_rows
    state = dataclasses.replace(state, active=state.active & ~idle)
    if pixels.dtype != jnp.uint8:
        raise ValueError(f"pixels must be uint8 [B, S, S, 3] (encode_frames normalises them), got {pixels.dtype}")
    frame = encode_frames(st.model, params, pixels)
    frame_vox, origin = frame_voxels(st, state, depth, pose, intrinsics)
    state = store_frame(st, dataclasses.replace(state, origin=origin), frame, frame_vox)
    phrase = draw_phrase(state.seed, state.turn)
    starts = state.active & (state.turn % a.window_turns == 0)
    turns = state.active & ~starts

    def skip(_):
        return Prefilled(Window.of(state), jnp.zeros((st.batch_size, st.model.llm.hidden_size), frame.dtype),
                         jnp.zeros((2,), jnp.int32))

    start_fn = start_fn or window_start
    started = jax.lax.cond(starts.any(), lambda _: start_fn(st, params, state, starts, phrase, frame, frame_vox),
                           skip, None)
    state = started.window.into(state)
    prompted = jax.lax.cond(turns.any(), lambda _: later_turn(st, params, state, turns, phrase, frame, frame_vox),
                            lambda _: started, None)
    hidden = jnp.where(starts[:, None], started.last, prompted.last)
    tokens = started.tokens + jnp.where(turns.any(), prompted.tokens, 0)  # no later turn: prompted is started
    state = dataclasses.replace(prompted.window.into(state), prefill_tokens=state.prefill_tokens + tokens)
    decoded = decode_actions(st, params, state.cache, state.next_pos, hidden, state.active)
    actions = decoded.actions

    stopped = (actions == 0).any(axis=1)
    ids = jnp.asarray(lay.action_ids, jnp.int32)
    closing = [ids[jnp.maximum(actions[:, -1], 0)], jnp.full_like(actions[:, 0], lay.im_end)]
    if lay.tail == 3:
        closing.append(jnp.full_like(actions[:, 0], lay.newline))  # training format: "<|im_end|>\n"
    state = dataclasses.replace(
        state, cache=decoded.cache, next_pos=decoded.next_pos,
        active=(state.active & ~stopped) | idle,
        turn=state.turn + state.active.astype(jnp.int32),
        steps=state.steps + (actions >= 0).sum(axis=1).astype(jnp.int32),
        tail=jnp.where(state.active[:, None], jnp.stack(closing, axis=1), state.tail),
    )
    aux = {"phrase": phrase, "window_start": starts, "hidden": decoded.hidden, "action_logits": decoded.logits,
           "overflow": decoded.cache.overflow}
    return state, actions, aux
