"""One agent turn for all B rows: `agent_step(st, params, state, pixels, ...) -> AgentTurn`.

    encode the frame, store it (agent.context.store_frame), draw the observation phrase, then
    window_start     under lax.cond, only when some row starts a window (in lanes with agent.start_lanes:
                     agent.lanes; the starters beyond the lanes wait a turn)
    later_turn       under lax.cond, only when some row continues its window
    decode_actions   greedy decoding of up to `actions_per_turn` action tokens
(the pieces: agent.turn). One executable serves every turn, on the host or inside a jitted `lax.scan` over an
episode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from streamvln_jax.agent.context import frame_voxels, store_frame
from streamvln_jax.agent.lanes import lane_counts, lane_window_start, waiting_rows
from streamvln_jax.agent.state import AgentState, AgentStatic, Window, draw_phrase
from streamvln_jax.config import PRUNING_MODES
from streamvln_jax.agent.turn import Prefilled, decode_actions, later_turn, window_start
from streamvln_jax.model.llava import encode_frames
from streamvln_jax.protocols import PrefillTokens


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class AgentTurn:
    """What one turn gives for all B rows."""

    state: AgentState
    actions: jax.Array  # int32 [B, A]: -1 after STOP, for rows not stepped and for rows that wait
    phrase: jax.Array  # int32 [B] the observation phrase drawn (docs/streamvln_facts.md, "Streaming inference")
    window_start: jax.Array  # bool [B] the rows that started a window
    hidden: jax.Array  # [B, A, D] the hidden state at each decision
    action_logits: jax.Array  # float32 [B, A, 4]
    overflow: jax.Array  # bool [B] the KV cache ran out of slots
    waiting: jax.Array  # bool [B] window starters beyond the lanes (agent.start_lanes): not stepped, next turn


def agent_step(st: AgentStatic, params: dict, state: AgentState, pixels: jax.Array,
               step_rows: jax.Array | None = None, depth: jax.Array | None = None, pose: jax.Array | None = None,
               intrinsics: jax.Array | None = None) -> AgentTurn:
    """One turn for every row (or only the rows where step_rows [B] is True; the others keep their state, as
    a server needs when only some sessions sent a frame). pixels uint8 [B, S, S, 3] already resized
    (docs/streamvln_facts.md, "Image preprocessing"). With agent.pruning != "none", depth [B, H, W] float32
    metres (planar z-depth), pose [B, 4, 4] camera-to-world (OpenCV camera axes) and intrinsics [B, 4, 4] of
    that depth image are required. With agent.start_lanes, at most max(start_lanes) rows start a window per
    turn; the other starters wait (`AgentTurn.waiting`: not stepped, their state untouched)."""
    lay, a = st.layout, st.agent
    if a.pruning not in PRUNING_MODES:
        raise ValueError(f"agent.pruning must be one of {PRUNING_MODES}, got {a.pruning!r}")
    if a.pruning != "none" and (depth is None or pose is None or intrinsics is None):
        raise ValueError(f"agent.pruning={a.pruning!r} needs depth, pose and intrinsics every turn")
    lanes = bool(lane_counts(st))
    waiting = waiting_rows(st, state, step_rows) if lanes else jnp.zeros_like(state.active)
    if lanes:
        step_rows = ~waiting if step_rows is None else step_rows & ~waiting
    start = lane_window_start if lanes else window_start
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
                         PrefillTokens.zeros())

    started = jax.lax.cond(starts.any(), lambda _: start(st, params, state, starts, phrase, frame, frame_vox),
                           skip, None)
    state = started.window.into(state)
    prompted = jax.lax.cond(turns.any(), lambda _: later_turn(st, params, state, turns, phrase, frame, frame_vox),
                            lambda _: started, None)
    hidden = jnp.where(starts[:, None], started.last, prompted.last)
    later = jax.tree.map(lambda n: jnp.where(turns.any(), n, 0), prompted.tokens)  # no later turn: prompted is started
    state = dataclasses.replace(prompted.window.into(state),
                                prefill_tokens=state.prefill_tokens + started.tokens + later)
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
    return AgentTurn(state=state, actions=actions, phrase=phrase, window_start=starts, hidden=decoded.hidden,
                     action_logits=decoded.logits, overflow=decoded.cache.overflow, waiting=waiting)
