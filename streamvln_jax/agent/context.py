"""What a window's context is made of: the frame store (slow memory) and the pruning context map.

The frame store keeps the visual tokens of past turns' frames at a doubling stride, so memory stays bounded with
uniform coverage; at a window start `memory_tokens` samples `memory_frames` of them uniformly over the past. With
voxel pruning (docs/pruning.md), the context map records, for the window's memory frames and streaming frames,
each visual token's voxel id and cache slot; `context_keep` says which of them pruning keeps, and
`invalidate_pruned` masks the slots of those it no longer keeps.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from streamvln_jax.agent import pruning
from streamvln_jax.agent.state import F32, AgentState, AgentStatic
from streamvln_jax.model import kv_cache as kvc

# ---------------------------------------------------------------------------------------------- frame store


def store_frame(st: AgentStatic, state: AgentState, tokens: jax.Array, voxels: jax.Array) -> AgentState:
    """Keep the current turn's visual tokens (and their voxel ids) when the turn is on the store's stride; a full
    store drops every other frame and doubles its stride, so memory stays bounded with uniform coverage.

    Frames never move: thinning permutes only the small logical -> physical slot map (the dropped frames'
    slots become the free ones at its end), so the store is written in place, one frame per turn."""
    cap = st.agent.frame_store_capacity
    b = st.batch_size
    write = state.active & (state.turn % state.store_stride == 0)
    free = jnp.take_along_axis(state.store_map, jnp.minimum(state.store_count, cap - 1)[:, None], axis=1)[:, 0]
    slot = jnp.where(write, free, cap)  # out of range -> dropped
    rows = jnp.arange(b)
    store = state.store_tokens.at[rows, slot].set(tokens.astype(state.store_tokens.dtype), mode="drop")
    store_vox = state.store_voxels.at[rows, slot].set(voxels, mode="drop")
    count = state.store_count + write.astype(jnp.int32)
    full = count >= cap
    thinned = jnp.concatenate([state.store_map[:, ::2], state.store_map[:, 1::2]], axis=1)  # logical i <- 2i
    return dataclasses.replace(state, store_tokens=store, store_voxels=store_vox,
                               store_map=jnp.where(full[:, None], thinned, state.store_map),
                               store_count=jnp.where(full, cap // 2, count),
                               store_stride=jnp.where(full, state.store_stride * 2, state.store_stride))


def memory_slots(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames] store slots of the frames at steps 0, t0/M, ..., (M-1) t0/M of the window starting at
    step t0 = turn * actions_per_turn (docs/streamvln_facts.md, "Streaming inference"); the nearest stored
    earlier frame is used once the store has thinned (exact for episodes shorter than capacity *
    actions_per_turn steps)."""
    a = st.agent
    t0 = state.turn * a.actions_per_turn
    step_stride = jnp.maximum(t0 // a.memory_frames, 1)
    steps = jnp.arange(a.memory_frames)[None, :] * step_stride[:, None]
    turns = steps // a.actions_per_turn
    return jnp.clip(turns // state.store_stride[:, None], 0, jnp.maximum(state.store_count - 1, 0)[:, None])


def stored_slots(state: AgentState, logical: jax.Array) -> jax.Array:
    """Physical store slots [B, N] of logical slots [B, N]."""
    return jnp.take_along_axis(state.store_map, logical, axis=1)


def memory_tokens(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames * tpf, D]: the memory frames' visual tokens."""
    frames = jnp.take_along_axis(state.store_tokens, stored_slots(state, memory_slots(st, state))[:, :, None, None],
                                 axis=1)
    return frames.reshape(st.batch_size, st.memory_tokens, -1)


def memory_voxels(st: AgentStatic, state: AgentState) -> jax.Array:
    """[B, memory_frames, tpf] voxel ids of the memory frames; -1 (never kept) where the window has no memory."""
    vox = jnp.take_along_axis(state.store_voxels, stored_slots(state, memory_slots(st, state))[:, :, None], axis=1)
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
                                  grid=st.grid, reduce=a.depth_reduce, max_depth=a.max_depth,
                                  min_depth=a.min_depth)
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


def invalidate_pruned(st: AgentStatic, cache: kvc.KVCache, rows: jax.Array, keep: jax.Array,
                      context_slots: jax.Array) -> kvc.KVCache:
    """Invalidate the cache slots of the context tokens that pruning no longer keeps, in the given rows."""
    b = st.batch_size
    slots = context_slots.reshape(b, -1)
    where = jnp.where((slots >= 0) & rows[:, None], slots, cache.capacity)  # others -> out of range, dropped
    drop = jnp.zeros((b, cache.capacity), bool).at[jnp.arange(b)[:, None], where].set(~keep.reshape(b, -1),
                                                                                         mode="drop")
    return kvc.invalidate(cache, drop)
