"""The streaming agent: slow-fast context on a fixed-shape KV cache (REFERENCE Part I §0, §5)."""

from streamvln_jax.agent.core import AgentState, AgentStatic, agent_step, init_state, reset_rows
from streamvln_jax.agent.streaming import StreamingAgent

__all__ = ["AgentState", "AgentStatic", "StreamingAgent", "agent_step", "init_state", "reset_rows"]
