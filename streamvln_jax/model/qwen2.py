"""Qwen2 decoder (docs/streamvln_facts.md, "Qwen2 language model"): GQA with q/k/v bias, rotate-half RoPE, float32
RMSNorm, SwiGLU, untied lm_head. Layers are stacked and scanned. Two entry points share one layer body:
`decoder_hidden` (full causal forward, no cache) and `cached_forward` (a chunk written into a KVCache).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from streamvln_jax.config import ModelConfig
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.layers import F32, apply_rope, attention, dense, rms_norm, rope_tables, scan_layers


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


def _finish(cfg: ModelConfig, lp: dict, x: jax.Array, attn_out: jax.Array) -> jax.Array:
    x = x + jnp.einsum("bthk,hkd->btd", attn_out, lp["o_kernel"].astype(attn_out.dtype))
    h = rms_norm(x, lp["post_norm"], cfg.llm.rms_norm_eps)
    gated = jax.nn.silu(dense(h, lp["gate_kernel"])) * dense(h, lp["up_kernel"])
    return x + dense(gated, lp["down_kernel"])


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
    if positions is None:
        positions = jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32), (b, t))
    causal = positions[:, None, :] <= positions[:, :, None]
    mask = causal if attention_mask is None else causal & attention_mask[:, None, :].astype(bool)
    cos, sin = rope_tables(positions, cfg.llm.head_dim, cfg.llm.rope_theta)

    def body(x, lp):
        q, k, v = _qkv(cfg, lp, x, cos, sin)
        return _finish(cfg, lp, x, attention(q, k, v, mask)), None

    x, _ = scan_layers(body, embeds.astype(jnp.dtype(cfg.dtype)), params["llm"]["layers"], cfg.remat)
    return final_norm(cfg, params, x)


def lm_logits(cfg: ModelConfig, params: dict, embeddings: jax.Array, attention_mask: jax.Array | None = None
              ) -> jax.Array:
    """float32 logits [B, T, vocab] of a full causal forward without cache."""
    return logits_from_hidden(cfg, params, decoder_hidden(cfg, params, embeddings, attention_mask))


def cached_forward(cfg: ModelConfig, params: dict, cache: kvc.KVCache, embeds: jax.Array, positions: jax.Array,
                   token_valid: jax.Array, counts: jax.Array) -> tuple[jax.Array, kvc.KVCache]:
    """Write a right-padded chunk into the cache at each row's length and attend over the whole cache.

    embeds [B, T, D]; positions int [B, T] (RoPE positions); token_valid bool [B, T] (False for padding and
    for masked tokens); counts int [B]: how many slots each row advances (its real tokens, a prefix of the chunk;
    rows with 0 write nothing that stays). Prefill and one-token decode are the same call.
    Returns the final-normed hidden states [B, T, D] and the updated cache.
    """
    t = embeds.shape[1]
    slots = kvc.write_slots(cache, t)
    in_range = slots < cache.capacity
    cache = kvc.update_meta(cache, positions, token_valid & in_range, counts)
    mask = kvc.attention_mask(cache, positions)
    cos, sin = rope_tables(positions, cfg.llm.head_dim, cfg.llm.rope_theta)

    def body(x, layer):
        lp, k_cache, v_cache = layer
        q, k, v = _qkv(cfg, lp, x, cos, sin)
        k_cache = kvc.write_layer(k_cache, k, slots)
        v_cache = kvc.write_layer(v_cache, v, slots)
        out = attention(q, k_cache.astype(q.dtype), v_cache.astype(q.dtype), mask)
        return _finish(cfg, lp, x, out), (k_cache, v_cache)

    x, (k_new, v_new) = scan_layers(body, embeds.astype(jnp.dtype(cfg.dtype)),
                                    (params["llm"]["layers"], cache.k, cache.v))
    cache = kvc.KVCache(k=k_new, v=v_new, pos=cache.pos, valid=cache.valid, length=cache.length,
                        overflow=cache.overflow)
    return final_norm(cfg, params, x), cache
