"""The streaming agent as pure functions of (params, state, inputs) -> (state, outputs): the index of its parts.

StreamVLN's slow-fast context (docs/streamvln_facts.md, "Streaming inference"): a window of `window_turns`
dialogue turns lives in the KV cache (fast context); at every window start the row's cache is reset and
re-prefilled with system + instruction + `memory_frames` memory frames sampled uniformly from the whole past
(slow context) + the current frame (with agent.reuse_instruction_prefix, the default, a later window start
keeps the system + instruction slots, identical in every window, and prefills the rest). Every turn prefills the current
frame and its text, then decodes up to `actions_per_turn` action tokens constrained to the four action ids.
Everything has static shapes; rows start windows and episodes independently.

The parts, bottom up:

    agent.state    AgentStatic (hashable), AgentState (the pytree carried between turns), Window (the part of
                   the state a turn's prefill and decode rewrite), init_state, reset_rows, draw_phrase
    agent.context  the frame store and memory sampling (slow context); the pruning context map and keep masks
    agent.turn     prefill -> Chunk, window_start / later_turn -> Prefilled, decode_actions -> Decoded
    agent.lanes    window starts in lanes (agent.start_lanes)
    agent.step     agent_step -> AgentTurn, one turn for all B rows (two lax.conds run each prefill only when a
                   row needs it)

This module re-exports them, so `from streamvln_jax.agent.core import agent_step` keeps working.
"""

from streamvln_jax.agent.context import (chunk_keep, context_keep, frame_voxels, invalidate_pruned, memory_slots,
                                         memory_tokens, memory_voxels, store_frame)
from streamvln_jax.agent.prompts import NUM_PHRASES
from streamvln_jax.agent.state import (F32, PRUNING_MODES, AgentState, AgentStatic, Window, draw_phrase, init_state,
                                       reset_rows)
from streamvln_jax.agent.step import AgentTurn, agent_step
from streamvln_jax.agent.turn import (Chunk, Decoded, Prefilled, action_logits, chunk_lengths, decode_actions,
                                      expand_placeholders, later_turn, prefill, repetition_penalty, visual_slots,
                                      window_start)

__all__ = [
    "F32", "NUM_PHRASES", "PRUNING_MODES", "AgentState", "AgentStatic", "AgentTurn", "Chunk", "Decoded", "Prefilled",
    "Window",
    "action_logits", "agent_step", "chunk_keep", "chunk_lengths", "context_keep", "decode_actions", "draw_phrase",
    "expand_placeholders", "frame_voxels", "init_state", "invalidate_pruned", "later_turn", "memory_slots",
    "memory_tokens", "memory_voxels", "prefill", "repetition_penalty", "reset_rows", "store_frame", "visual_slots",
    "window_start",
]
