"""Sharded inference: the agent's params and state laid out over a (data, fsdp, tensor) mesh by the trainer's rules.

Params use `streamvln_jax.sharding.param_shardings` (the one rules table: heads / kv_heads / mlp / vocab over `tensor`,
`embed` over `fsdp`). The state's per-row fields put their batch axis over (data, fsdp); the KV cache
[L, B, S, KV, D] also puts its kv heads over `tensor`, as the k/v projections that write it. A dimension that
does not divide by its mesh axes is replicated, as in training. With mesh=None everything stays on one device.
"""

from __future__ import annotations

from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding

from streamvln_jax.config import MeshConfig, ModelConfig
from streamvln_jax import sharding as shd

# Logical axes of the cache arrays; every other state field is (batch, ...) or shared by all rows.
CACHE_AXES = {"k": ("layers", "batch", "seq", "kv_heads", "head_dim"),
              "v": ("layers", "batch", "seq", "kv_heads", "head_dim")}
SHARED_FIELDS = ("turn_ids", "turn_len", "prefill_tokens")  # prompt ids by phrase, counters: not per row


def make_mesh(mesh_cfg: MeshConfig, devices=None) -> Mesh:
    """The inference mesh from `mesh.*` (the trainer's mesh builder)."""
    return shd.make_mesh(mesh_cfg, devices)


def param_shardings(model_cfg: ModelConfig, mesh: Mesh) -> dict:
    return shd.param_shardings(model_cfg, mesh)


def _sharding(mesh: Mesh, shape, axes) -> NamedSharding:
    return NamedSharding(mesh, shd.spec_for(shape, axes, mesh))


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """NamedShardings for an AgentState (or its abstract shapes) on `mesh`."""
    def field(path, leaf):
        names = [getattr(k, "name", None) for k in path]
        shape = leaf.shape
        if names[-1] in SHARED_FIELDS or not shape:
            return shd.replicated(mesh)
        if names[0] == "cache" and names[-1] in CACHE_AXES:
            return _sharding(mesh, shape, CACHE_AXES[names[-1]])
        return _sharding(mesh, shape, ("batch",) + (None,) * (len(shape) - 1))

    return jax.tree_util.tree_map_with_path(field, state)


def batch_sharding(mesh: Mesh, shape) -> NamedSharding:
    """Per-row inputs (pixels, rows, depth, poses): rows over (data, fsdp) when they divide."""
    return _sharding(mesh, shape, ("batch",) + (None,) * (len(shape) - 1))


def describe(mesh: Mesh | None) -> str:
    return "one device" if mesh is None else shd.describe(mesh)
