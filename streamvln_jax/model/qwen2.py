"""Qwen2 decoder (docs/streamvln_facts.md, "Qwen2 language model"): GQA with q/k/v bias, rotate-half RoPE, float32
RMSNorm, SwiGLU, untied lm_head. Layers are stacked and scanned. Two entry points share one layer body:
`decoder_hidden` (full causal forward, no cache) and `cached_forward` (a chunk written into a KVCache).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from streamvln_jax.config import ModelConfig
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.layers import (F32, apply_rope, attention, dense, rms_norm, rope_tables, scan_layers,
                                       token_blocks)


MLP_BLOCK_BYTES = 1 << 29  # cached_forward: the MLP's intermediate activations per block of tokens (0.5 GB)


def embed_tokens(cfg: ModelConfig, params: dict, ids: jax.Array) -> jax.Array:
    """ids int [B, T] -> [B, T, hidden]; negative ids (visual placeholders) embed as row 0, to be replaced."""
    table = params["llm"]["embed"]
    return jnp.take(table, jnp.maximum(ids, 0), axis=0).astype(jnp.dtype(cfg.dtype))


def _qkv(cfg: ModelConfig, lp: dict, x: jax.Array, cos: jax.Array, sin: jax.Array):
    h = rms_norm(x, lp["input_norm"], cfg.llm.rms_norm_eps)

    def proj(name):
        return jnp.einsum("btd,dhk->bthk", h, lp[f"{name}_kernel"].astype(h.dtype)) + lp[f"{name}_bias"].astype(h.dtype)

    q, k, v = proj("q"), proj("k"), proj("v")
    return apply_rope(q, cos, sin), apply_rope(k, cos, sin), v


def _mlp(cfg: ModelConfig, lp: dict, x: jax.Array) -> jax.Array:
    h = rms_norm(x, lp["post_norm"], cfg.llm.rms_norm_eps)
    gated = jax.nn.silu(dense(h, lp["gate_kernel"])) * dense(h, lp["up_kernel"])
    return x + dense(gated, lp["down_kernel"])


def _finish(cfg: ModelConfig, lp: dict, x: jax.Array, attn_out: jax.Array, mlp_bytes: int | None = None
            ) -> jax.Array:
    """Attention output projection + residual, then the SwiGLU MLP + residual. With `mlp_bytes`, the MLP runs
    over blocks of tokens whose [B, block, intermediate] activations stay under that many bytes (it is per
    token, so the result is the same; a batch-32 window start otherwise holds three 4.7 GB intermediates)."""
    x = x + jnp.einsum("bthk,hkd->btd", attn_out, lp["o_kernel"].astype(attn_out.dtype))
    if mlp_bytes is None:
        return _mlp(cfg, lp, x)
    b, t, _ = x.shape
    block = max(1, mlp_bytes // (b * cfg.llm.intermediate_size * jnp.dtype(x.dtype).itemsize))
    return token_blocks(lambda y: _mlp(cfg, lp, y), x, block)


def final_norm(cfg: ModelConfig, params: dict, x: jax.Array) -> jax.Array:
    return rms_norm(x, params["llm"]["final_norm"], cfg.llm.rms_norm_eps)


def logits_from_hidden(cfg: ModelConfig, params: dict, hidden: jax.Array) -> jax.Array:
    """Normed hidden [..., D] -> float32 logits [..., vocab]."""
    return jnp.einsum("...d,dv->...v", hidden, params["llm"]["lm_head"].astype(hidden.dtype),
                      preferred_element_type=F32)


def decoder_hidden(cfg: ModelConfig, params: dict, embeds: jax.Array, attention_mask: jax.Array | None = None,
                   positions: jax.Array | None = None) -> jax.Array:
    """Full causal forward without cache. embeds [B, T, D]; attention_mask bool [B, T] (right padding);
    positions default to arange(T) as HF's cache_position. Returns the final-normed hidden states."""
    b, t, _ = embeds.shape
    lengths = None  # with default positions the mask is index-causal + right padding: fused kernels take it as is
    if positions is None:
        positions = jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32), (b, t))
        lengths = jnp.full((b,), t, jnp.int32) if attention_mask is None else attention_mask.sum(-1, dtype=jnp.int32)
    causal = positions[:, None, :] <= positions[:, :, None]
    mask = causal if attention_mask is None else causal & attention_mask[:, None, :].astype(bool)
    cos, sin = rope_tables(positions, cfg.llm.head_dim, cfg.llm.rope_theta)

    def body(x, lp):
        q, k, v = _qkv(cfg, lp, x, cos, sin)
        return _finish(cfg, lp, x, attention(q, k, v, mask, lengths)), None

    x, _ = scan_layers(body, embeds.astype(jnp.dtype(cfg.dtype)), params["llm"]["layers"], cfg.remat)
    return final_norm(cfg, params, x)


def lm_logits(cfg: ModelConfig, params: dict, embeddings: jax.Array, attention_mask: jax.Array | None = None
              ) -> jax.Array:
    """float32 logits [B, T, vocab] of a full causal forward without cache."""
    return logits_from_hidden(cfg, params, decoder_hidden(cfg, params, embeddings, attention_mask))


@dataclasses.dataclass(frozen=True)
class TokenBlock:
    """A right-padded block of tokens for `cached_forward`: embeds [B, T, D]; positions int [B, T] (RoPE
    positions); valid bool [B, T] (False for padding and for masked tokens); counts int [B]: how many slots each
    row advances (its real tokens, a prefix of the block; rows with 0 write nothing that stays)."""

    embeds: jax.Array
    positions: jax.Array
    valid: jax.Array
    counts: jax.Array


def cached_forward(cfg: ModelConfig, params: dict, cache: kvc.KVCache, block: TokenBlock, *,
                   lengths: tuple[int, ...] | None = None, branch: jax.Array | None = None,
                   slot_buckets: tuple[int, ...] | None = None,
                   keep: jax.Array | None = None) -> tuple[jax.Array, kvc.KVCache]:
    """Write a right-padded chunk (`block`) into the cache at each row's length and attend over the whole cache.
    Prefill and one-token decode are the same call.
    `lengths` (static, increasing, the last = T) and `branch` (traced index into them): compute only the first
    lengths[branch] tokens of the chunk (the rest must be padding: token_valid False); their hidden states are
    as if the chunk had that length, the others' are unspecified.
    `slot_buckets` (static, increasing, the last = the capacity): attend over the shortest prefix of the cache
    that holds every row's filled slots (`lax.switch`; slots past a row's length are never valid, so real tokens
    get the same result as over all slots; queries that attend nowhere, padding, differ).
    `keep` int [B] (optional): only token keep[b]'s hidden state is wanted. The last layer's K/V of every token
    are written as always, but its attention, output projection and MLP run for that one token (nothing reads
    the others'), as HF's logits_to_keep=1 would allow but does not do; the hidden states returned are [B, 1, D].
    Returns the final-normed hidden states [B, T, D] (or [B, 1, D]) and the updated cache.

    The whole cache rides in the layer scan's carry and layer i's K/V are scattered into it in place (a while-loop
    buffer XLA updates without copying; scanning it as xs and rebuilding it as ys allocates a second cache). Only
    the per-layer pieces branch on the chunk length (`lax.switch` over small arrays), never the cache: a switch
    whose branches each update the cache makes XLA copy it into every branch.
    """
    embeds, positions, token_valid, counts = block.embeds, block.positions, block.valid, block.counts
    t = embeds.shape[1]
    lengths = lengths or (t,)
    if lengths[-1] != t or list(lengths) != sorted(lengths):
        raise ValueError(f"cached_forward: lengths {lengths} must increase up to the chunk length {t}")
    slots = kvc.write_slots(cache, t)
    in_range = slots < cache.capacity
    cache = kvc.update_meta(cache, positions, token_valid & in_range, counts)
    mask = kvc.attention_mask(cache, positions)
    cos, sin = rope_tables(positions, cfg.llm.head_dim, cfg.llm.rope_theta)
    if slot_buckets and (slot_buckets[-1] != cache.capacity or list(slot_buckets) != sorted(slot_buckets)):
        raise ValueError(f"cached_forward: slot_buckets {slot_buckets} must increase up to the capacity "
                         f"{cache.capacity}")
    slot_branch = jnp.minimum(jnp.searchsorted(jnp.asarray(slot_buckets or (cache.capacity,)), cache.length.max()),
                              len(slot_buckets or (0,)) - 1)

    def attend_slots(q, k_i, v_i, m):
        if not slot_buckets or len(slot_buckets) == 1:
            return attention(q, k_i, v_i, m)
        return jax.lax.switch(slot_branch, [lambda q, k, v, m, s=s: attention(q, k[:, :s], v[:, :s], m[..., :s])
                                            for s in slot_buckets], q, k_i, v_i, m)

    def by_length(make):
        """make(n) -> fn of arrays with T-long axis 1; run the one for lengths[branch], padded back to T."""
        if len(lengths) == 1:
            return make(t)
        return lambda *xs: jax.lax.switch(branch, [make(n) for n in lengths], *xs)

    def pad(y, like, n):
        return y if n == t else jnp.concatenate([y, like[:, n:].astype(y.dtype)], axis=1)

    def body(carry, lp):
        x, k_all, v_all, i = carry

        def project(n):
            def go(x):
                q, k, v = _qkv(cfg, lp, x[:, :n], cos[:, :n], sin[:, :n])
                return tuple(pad(y, jnp.zeros(x.shape[:2] + y.shape[2:], y.dtype), n) for y in (q, k, v))
            return go

        def attend(n):
            def go(x, q, k_i, v_i):
                out = attend_slots(q[:, :n], k_i.astype(q.dtype), v_i.astype(q.dtype), mask[:, :n])
                return pad(_finish(cfg, lp, x[:, :n], out, MLP_BLOCK_BYTES), x, n)
            return go

        def attend_kept(x, q, k_i, v_i):  # the last layer with `keep`: one query per row, broadcast back to T
            at = keep[:, None]
            x1, m1 = jnp.take_along_axis(x, at[:, :, None], 1), jnp.take_along_axis(mask, at[:, :, None], 1)
            out = attend_slots(jnp.take_along_axis(q, at[:, :, None, None], 1), k_i.astype(q.dtype),
                               v_i.astype(q.dtype), m1)
            return jnp.broadcast_to(_finish(cfg, lp, x1, out), x.shape)

        q, k, v = by_length(project)(x)
        k_all = kvc.write_layer_at(k_all, i, k, slots)
        v_all = kvc.write_layer_at(v_all, i, v, slots)
        layer_kv = (kvc.layer(k_all, i), kvc.layer(v_all, i))
        if keep is None:
            x = by_length(attend)(x, q, *layer_kv)
        else:  # a constant predicate when the layers are unrolled: XLA keeps only the taken branch
            x = jax.lax.cond(i == num_layers - 1, attend_kept, by_length(attend), x, q, *layer_kv)
        return (x, k_all, v_all, i + 1), None

    layers = params["llm"]["layers"]
    num_layers = len(layers) if isinstance(layers, tuple) else jax.tree.leaves(layers)[0].shape[0]
    x = embeds.astype(jnp.dtype(cfg.dtype))
    (x, k_new, v_new, _), _ = scan_layers(body, (x, cache.k, cache.v, jnp.int32(0)), layers)
    cache = kvc.KVCache(k=k_new, v=v_new, pos=cache.pos, valid=cache.valid, length=cache.length,
                        overflow=cache.overflow)
    if keep is not None:
        x = x[:, :1]  # every token holds keep's hidden state after the last layer
    return final_norm(cfg, params, x), cache
