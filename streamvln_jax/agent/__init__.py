"""The streaming agent: slow-fast context on a fixed-shape KV cache
(docs/streamvln_facts.md, "The paper in brief", "Streaming inference"), with optional voxel-based spatial pruning
(docs/streamvln_facts.md, "Voxel pruning")."""

from streamvln_jax.agent.core import AgentState, AgentStatic, agent_step, init_state, reset_rows
from streamvln_jax.agent.pruning import token_voxel_ids, voxel_prune_mask
from streamvln_jax.agent.streaming import StreamingAgent

__all__ = ["AgentState", "AgentStatic", "StreamingAgent", "agent_step", "init_state", "reset_rows",
           "token_voxel_ids", "voxel_prune_mask"]
