"""JAX-free client of the StreamVLN policy server (Python >= 3.9; NumPy, msgpack and websockets only)."""

from streamvln_jax.client.policy_client import PolicyClient, ServerError, ServerTimeout
from streamvln_jax.client.protocol import ProtocolError

__all__ = ["PolicyClient", "ProtocolError", "ServerError", "ServerTimeout"]
