"""The streaming agent: slow-fast context on a fixed-shape KV cache
(docs/streamvln_facts.md, "The paper in brief", "Streaming inference"), with optional voxel-based spatial pruning
(docs/streamvln_facts.md, "Voxel pruning"), as pure functions of (params, state, inputs) -> (state, outputs) and
a host wrapper.

A window of `window_turns` dialogue turns lives in the KV cache (fast context); at every window start the row's
cache is reset and re-prefilled with system + instruction + `memory_frames` memory frames sampled uniformly from
the whole past (slow context) + the current frame (with agent.reuse_instruction_prefix, the default, a later
window start keeps the system + instruction slots, identical in every window, and prefills the rest). Every turn
prefills the current frame and its text, then decodes up to `actions_per_turn` action tokens constrained to the
four action ids. Everything has static shapes; rows start windows and episodes independently.

The modules, bottom up:

    agent.prompts    the prompt layout and its phrase variants
    agent.pruning    voxel ids of visual tokens and the keep mask
    agent.state      AgentStatic (hashable), AgentState (the pytree carried between turns), Window (the part of
                     the state a turn's prefill and decode rewrite), init_state, reset_rows, state_shardings
    agent.context    the frame store and memory sampling (slow context); the pruning context map and keep masks
    agent.turn       the prefills and decode_actions
    agent.lanes      window starts in lanes of a few rows (agent.start_lanes)
    agent.step       agent_step -> AgentTurn, one turn for all B rows
    agent.streaming  StreamingAgent: tokenising, frame resizing and the jitted turn on the host
"""

from streamvln_jax.agent.pruning import token_voxel_ids, voxel_prune_mask
from streamvln_jax.agent.state import AgentState, AgentStatic, init_state, reset_rows
from streamvln_jax.agent.streaming import StreamingAgent
from streamvln_jax.agent.step import AgentTurn, agent_step

__all__ = ["AgentState", "AgentStatic", "AgentTurn", "StreamingAgent", "agent_step", "init_state", "reset_rows",
           "token_voxel_ids", "voxel_prune_mask"]
