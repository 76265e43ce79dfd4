"""The streaming agent as pure functions of (params, state, inputs) -> (state, outputs).

StreamVLN's slow-fast context (REFERENCE Part I §0, §5.3-§5.6): a window of `window_turns` dialogue turns lives
in the KV cache (fast context); at every window start the row's cache is reset and re-prefilled with system +
instruction + `memory_frames` memory frames sampled uniformly from the whole past (slow context) + the current
frame. Every turn prefills the current frame and its text, then decodes up to 4 action tokens constrained to the
four action ids. Everything has static shapes; rows start windows and episodes independently.

`agent_step` is one turn for all B rows. The window-start prefill runs under `lax.cond` only when some row
needs it, so one executable serves every turn, on the host or inside a jitted `lax.scan` over an episode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.agent.prompts import NUM_PHRASES, PromptLayout
from streamvln_jax.config import AgentConfig, ModelConfig
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.llava import encode_frames, splice_visual
from streamvln_jax.model.qwen2 import cached_forward, embed_tokens
from streamvln_jax.text.dialogue import IMAGE_PLACEHOLDER, MEMORY_PLACEHOLDER

F32 = jnp.float32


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


def store_frame(st: AgentStatic, state: AgentState, tokens: jax.Array) -> AgentState:
    """Keep the current turn's visual tokens when the turn is on the store's stride; a full store drops every
    other frame and doubles its stride, so memory stays bounded with uniform coverage of the past."""
    cap = st.agent.frame_store_capacity
    b = st.batch_size
    write = state.active & (state.turn % state.store_stride == 0)
    slot = jnp.where(write, state.store_count, cap)  # out of range -> dropped
    store = state.store_tokens.at[jnp.arange(b), slot].set(tokens.astype(state.store_tokens.dtype), mode="drop")
    count = state.store_count + write.astype(jnp.int32)
    full = count >= cap

    def halve(args):
        store, count, stride = args
        kept = jnp.concatenate([store[:, ::2], store[:, 1::2]], axis=1)  # slot i holds turn i*stride
        return (jnp.where(full[:, None, None, None], kept, store),
                jnp.where(full, cap // 2, count), jnp.where(full, stride * 2, stride))

    store, count, stride = jax.lax.cond(full.any(), halve, lambda a: a, (store, count, state.store_stride))
    return dataclasses.replace(state, store_tokens=store, store_count=count, store_stride=stride)


def memory_tokens(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames * tpf, D]: the frames at steps 0, t0/M, ..., (M-1) t0/M of the window starting at step
    t0 (REFERENCE Part I §4.3, §5.6), t0 = turn * actions_per_turn; the nearest stored earlier frame is used
    once the store has thinned (exact for episodes shorter than capacity * actions_per_turn steps)."""
    a = st.agent
    t0 = state.turn * a.actions_per_turn
    step_stride = jnp.maximum(t0 // a.memory_frames, 1)
    steps = jnp.arange(a.memory_frames)[None, :] * step_stride[:, None]
    turns = steps // a.actions_per_turn
    slots = jnp.clip(turns // state.store_stride[:, None], 0, jnp.maximum(state.store_count - 1, 0)[:, None])
    frames = jnp.take_along_axis(state.store_tokens, slots[:, :, None, None], axis=1)
    return frames.reshape(st.batch_size, st.memory_tokens, -1)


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


def prefill(st: AgentStatic, params: dict, cache: kvc.KVCache, next_pos: jax.Array, text: jax.Array,
            text_len: jax.Array, visual: jax.Array, out_len: int):
    """Prefill a chunk for the rows with text_len > 0. Returns (cache, next_pos, hidden state at the last slot)."""
    ids, vidx, count = expand_placeholders(st, text, text_len, out_len)
    embeds = splice_visual(embed_tokens(st.model, params, ids), visual, vidx)
    positions = next_pos[:, None] + jnp.arange(out_len, dtype=jnp.int32)[None, :]
    real = jnp.arange(out_len)[None, :] < count[:, None]
    hidden, cache = cached_forward(st.model, params, cache, embeds, positions, real, count)
    last = jnp.take_along_axis(hidden, jnp.maximum(count - 1, 0)[:, None, None], axis=1)[:, 0]
    return cache, next_pos + count, last


def window_start(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
                 frame: jax.Array):
    cache = kvc.reset_rows(state.cache, rows)
    next_pos = jnp.where(rows, 0, state.next_pos)
    has_memory = (state.turn > 0).astype(jnp.int32)
    b = jnp.arange(st.batch_size)
    text = state.start_ids[b, has_memory, phrase]
    text_len = jnp.where(rows, state.start_len[b, has_memory, phrase], 0)
    visual = jnp.concatenate([memory_tokens(st, state), frame.astype(state.store_tokens.dtype)], axis=1)
    return prefill(st, params, cache, next_pos, text, text_len, visual, st.start_chunk)


def later_turn(st: AgentStatic, params: dict, state: AgentState, rows: jax.Array, phrase: jax.Array,
               frame: jax.Array):
    text = jnp.concatenate([state.tail, state.turn_ids[phrase]], axis=1)
    text_len = jnp.where(rows, st.layout.tail + state.turn_len[phrase], 0)
    visual = jnp.concatenate([jnp.zeros((st.batch_size, st.memory_tokens, frame.shape[-1]), frame.dtype), frame],
                             axis=1)
    return prefill(st, params, state.cache, state.next_pos, text, text_len, visual, st.turn_chunk)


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
               step_rows: jax.Array | None = None):
    """One turn for every row (or only the rows where step_rows [B] is True; the others keep their state, as
    a server needs when only some sessions sent a frame). pixels uint8 [B, S, S, 3] already resized
    (REFERENCE Part I §1.2).

    Returns (state, actions int32 [B, A] with -1 after STOP and for rows not stepped, aux dict)."""
    lay, a = st.layout, st.agent
    idle = jnp.zeros_like(state.active) if step_rows is None else state.active & ~step_rows
    state = dataclasses.replace(state, active=state.active & ~idle)
    x = pixels.astype(F32) / 255.0
    frame = encode_frames(st.model, params, (x - 0.5) / 0.5)
    state = store_frame(st, state, frame)
    phrase = draw_phrase(state.seed, state.turn)
    starts = state.active & (state.turn % a.window_turns == 0)
    turns = state.active & ~starts

    def skip(_):
        return state.cache, state.next_pos, jnp.zeros((st.batch_size, st.model.llm.hidden_size), frame.dtype)

    cache, next_pos, hidden_start = jax.lax.cond(
        starts.any(), lambda _: window_start(st, params, state, starts, phrase, frame), skip, None)
    state_mid = dataclasses.replace(state, cache=cache, next_pos=next_pos)
    cache, next_pos, hidden_turn = jax.lax.cond(
        turns.any(), lambda _: later_turn(st, params, state_mid, turns, phrase, frame),
        lambda _: (cache, next_pos, hidden_start), None)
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
