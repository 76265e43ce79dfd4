"""An explicit, fixed-shape KV cache.

Every slot stores its RoPE position and a validity bit, so attention masks come from positions and validity only:
invalidating a slot is exactly like removing that token while the others keep their
positions. Rows fill independently: `length[b]` is the next free slot of row b. Writes past the capacity are
dropped (never clamped onto other slots) and flagged in `overflow`.

The k/v buffers [L, B, S, KV, D] are meant to be updated in place: `write_layer_at` scatters one layer's new
entries into the whole buffer (a loop carry or a donated input, which XLA updates without copying) and `layer`
reads one layer back; nothing rebuilds the buffer.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from streamvln_jax.config import ModelConfig


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class KVCache:
    k: jax.Array  # [L, B, S, KV, D]
    v: jax.Array  # [L, B, S, KV, D]
    pos: jax.Array  # [B, S] int32 RoPE position of each slot
    valid: jax.Array  # [B, S] bool
    length: jax.Array  # [B] int32 next free slot
    overflow: jax.Array  # [B] bool: a write went past the capacity

    @property
    def capacity(self) -> int:
        return self.k.shape[2]

    @property
    def batch_size(self) -> int:
        return self.k.shape[1]


def init_cache(cfg: ModelConfig, batch_size: int, capacity: int, dtype: str | None = None) -> KVCache:
    c = cfg.llm
    shape = (c.num_layers, batch_size, capacity, c.num_kv_heads, c.head_dim)
    dt = jnp.dtype(dtype or cfg.dtype)
    return KVCache(
        k=jnp.zeros(shape, dt),
        v=jnp.zeros(shape, dt),
        pos=jnp.zeros((batch_size, capacity), jnp.int32),
        valid=jnp.zeros((batch_size, capacity), bool),
        length=jnp.zeros((batch_size,), jnp.int32),
        overflow=jnp.zeros((batch_size,), bool),
    )


def write_slots(cache: KVCache, num_tokens: int) -> jax.Array:
    """Slot index [B, T] for a chunk of T tokens written at each row's current length."""
    return cache.length[:, None] + jnp.arange(num_tokens, dtype=jnp.int32)[None, :]


def update_meta(cache: KVCache, positions: jax.Array, token_valid: jax.Array, counts: jax.Array) -> KVCache:
    """Record positions/validity of a chunk and advance the lengths; the k/v layers are written in the scan."""
    b, t = positions.shape
    slots = write_slots(cache, t)
    rows = jnp.arange(b)[:, None]
    pos = cache.pos.at[rows, slots].set(positions.astype(jnp.int32), mode="drop")
    valid = cache.valid.at[rows, slots].set(token_valid, mode="drop")
    new_length = cache.length + counts.astype(jnp.int32)
    overflow = cache.overflow | (new_length > cache.capacity)
    return dataclasses.replace(cache, pos=pos, valid=valid, length=jnp.minimum(new_length, cache.capacity),
                               overflow=overflow)


def write_layer_at(k_all: jax.Array, layer: jax.Array, new: jax.Array, slots: jax.Array) -> jax.Array:
    """k_all [L, B, S, KV, D] <- new [B, T, KV, D] at (layer, row, slots [B, T]), a scatter into the given buffer
    (in place when it is a loop carry or a donated input); out-of-range slots are dropped."""
    rows = jnp.arange(new.shape[0])[:, None]
    return k_all.at[layer, rows, slots].set(new.astype(k_all.dtype), mode="drop")


def layer(k_all: jax.Array, index: jax.Array) -> jax.Array:
    """[B, S, KV, D] of layer `index` (traced) of k_all [L, B, S, KV, D]."""
    return jax.lax.dynamic_index_in_dim(k_all, index, axis=0, keepdims=False)


def attention_mask(cache: KVCache, query_pos: jax.Array) -> jax.Array:
    """bool [B, T, S]: a query attends to valid slots at positions <= its own."""
    return cache.valid[:, None, :] & (cache.pos[:, None, :] <= query_pos[:, :, None])


def invalidate(cache: KVCache, drop: jax.Array) -> KVCache:
    """Mark slots invalid where drop [B, S] is True (pruning); positions of the rest are untouched."""
    return dataclasses.replace(cache, valid=cache.valid & ~drop)


def truncate_rows(cache: KVCache, rows: jax.Array, length: jax.Array) -> KVCache:
    """Keep only slots [0, length[b]) of the rows where rows [B] is True (length int [B] or a scalar); the next
    write of such a row goes to slot length[b]. k/v need no clearing since validity masks them."""
    keep = jnp.arange(cache.capacity)[None, :] < jnp.broadcast_to(length, cache.length.shape)[:, None]
    cut = rows[:, None] & ~keep
    return dataclasses.replace(
        cache,
        valid=cache.valid & ~cut,
        length=jnp.where(rows, jnp.minimum(cache.length, length), cache.length).astype(cache.length.dtype),
        overflow=cache.overflow & ~rows,
    )


def reset_rows(cache: KVCache, rows: jax.Array) -> KVCache:
    """Empty the rows where rows [B] is True."""
    return truncate_rows(cache, rows, 0)
