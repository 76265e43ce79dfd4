"""Shared building blocks: norms, RoPE, masked attention (GQA), in the reference's precisions."""

from __future__ import annotations

import logging
import os

import jax
import jax.numpy as jnp

F32 = jnp.float32
logger = logging.getLogger(__name__)
NEG_INF = -1e30  # finite, so fully masked rows (padding queries) stay NaN-free


def rms_norm(x: jax.Array, weight: jax.Array, eps: float) -> jax.Array:
    # Qwen2RMSNorm: normalise in float32, cast back, then scale (docs/streamvln_facts.md, "Qwen2 language model").
    x32 = x.astype(F32)
    y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + eps)
    return weight.astype(x.dtype) * y.astype(x.dtype)


def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    x32 = x.astype(F32)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
    y = (x32 - mean) * jax.lax.rsqrt(var + eps)
    return (y * scale.astype(F32) + bias.astype(F32)).astype(x.dtype)


def dense(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    y = jnp.einsum("...i,ij->...j", x, kernel.astype(x.dtype))
    return y if bias is None else y + bias.astype(x.dtype)


def rope_tables(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos/sin [B, T, head_dim] in float32 for integer positions [B, T] (rotate-half layout)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=F32) / head_dim))
    freqs = positions.astype(F32)[..., None] * inv_freq
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x [B, T, H, D]; HF casts cos/sin to the activation dtype before rotating."""
    cos = cos[:, :, None, :].astype(x.dtype)
    sin = sin[:, :, None, :].astype(x.dtype)
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)
    return x * cos + rotated * sin


# Path choice by static shape. CPU (measured, tools/bench_model.py): the blocked path was faster from T = 16 up,
# so one-shot only up to T * S = 2^16 scores per (row, head) (decode over a 4,096-slot cache). GPU/TPU (not yet
# measured): XLA's fused one-shot path is kept unless its float32 scores for the whole call would pass
# ACCELERATOR_SCORE_BYTES (a 7B window start, 28 heads x 1,923 x 4,096, is 0.88 GB per row); then blocked.
ONE_SHOT_MAX_SCORES = 1 << 16
ACCELERATOR_SCORE_BYTES = 1 << 29
Q_BLOCK = 256
KV_BLOCK = 256


def one_shot_fits(b: int, t: int, s: int, h: int, backend: str | None = None) -> bool:
    """Whether `attention` takes the one-shot path for q [b, t, h, .] over s slots on this backend."""
    if (backend or jax.default_backend()) == "cpu":
        return t * s <= ONE_SHOT_MAX_SCORES
    return b * h * t * s * 4 <= ACCELERATOR_SCORE_BYTES


IMPLEMENTATIONS = ("one_shot", "blocked", "cudnn", "tpu_flash")
ATTENTION_ENV = "STREAMVLN_ATTENTION"  # auto (default) or one of IMPLEMENTATIONS, to force a path
_LOGGED: set = set()


def attention_impl(b: int, t: int, s: int, h: int, d: int, dtype, backend: str | None = None,
                   causal_lengths: bool = False) -> tuple[str, str]:
    """(implementation, why) of `attention` for q [b, t, h, d] over s slots; static, so one per traced shape.

    GPU: cuDNN's fused flash attention (jax.nn.dot_product_attention, implementation="cudnn") for bf16/fp16 with
    head_dim a multiple of 8 up to 128; the mask goes in as cuDNN's bias, or as causal + key lengths when the
    caller says it is one (`causal_lengths`). TPU: the Pallas flash kernel for causal + key-length masks on square
    shapes whose length is a multiple of 128 (arbitrary cache masks cannot be expressed to it). Otherwise XLA:
    the one-shot path where `one_shot_fits`, the blocked kernel beyond. STREAMVLN_ATTENTION forces a path."""
    backend = backend or jax.default_backend()
    forced = os.environ.get(ATTENTION_ENV, "auto")
    if forced != "auto":
        if forced not in IMPLEMENTATIONS:
            raise ValueError(f"{ATTENTION_ENV}={forced!r}: use auto or one of {IMPLEMENTATIONS}")
        return forced, f"forced by {ATTENTION_ENV}"
    low_precision = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
    if backend == "gpu" and low_precision and d % 8 == 0 and d <= 128:
        return "cudnn", "GPU, bf16/fp16, head_dim <= 128"
    if backend == "tpu" and causal_lengths and t == s and t % 128 == 0 and d % 128 == 0:
        return "tpu_flash", "TPU, causal + key-length mask"
    if one_shot_fits(b, t, s, h, backend):
        return "one_shot", "scores fit" if backend == "cpu" else f"scores fit ({backend}, no fused kernel here)"
    return "blocked", "scores too large for one shot"


def attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None,
              causal_lengths: jax.Array | None = None) -> jax.Array:
    """Grouped-query attention, the one entry point. q [B,T,H,D], k/v [B,S,KV,D], mask bool [B,T,S] (True =
    attend) or None. `causal_lengths` [B] (optional) says the mask is exactly "key j <= query i and j <
    causal_lengths[b]" (T == S), which lets the TPU kernel and cuDNN's causal mode take it without a dense mask.

    Scores and softmax in float32 (as the reference's eager/flash kernels accumulate). A query row that attends
    nowhere gets the mean of v over all S slots on every path. `attention_impl` picks the path; each choice is
    logged once per process."""
    b, t, h, d = q.shape
    impl, why = attention_impl(b, t, k.shape[1], h, d, q.dtype, causal_lengths=causal_lengths is not None)
    if impl not in _LOGGED:
        _LOGGED.add(impl)
        logger.info("attention: %s (%s), first used for q %s over %d slots", impl, why, (b, t, h, d), k.shape[1])
    if impl == "cudnn":
        return cudnn_attention(q, k, v, mask, causal_lengths)
    if impl == "tpu_flash":
        return tpu_flash_attention(q, k, v, causal_lengths)
    if impl == "one_shot":
        return one_shot_attention(q, k, v, mask)
    return blocked_attention(q, k, v, mask)


def _nowhere_to_mean(out: jax.Array, v: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Rows of out [B,T,H,D] whose mask row is all False -> the mean of v over all slots (the one-shot value)."""
    if mask is None:
        return out
    b, t, h, d = out.shape
    kv = v.shape[2]
    mean_v = jnp.mean(v.astype(F32), axis=1)  # [B, KV, D]
    mean_v = jnp.repeat(mean_v, h // kv, axis=1)[:, None].astype(out.dtype)  # [B, 1, H, D]
    return jnp.where(mask.any(axis=-1)[:, :, None, None], out, mean_v)


def cudnn_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None,
                    causal_lengths: jax.Array | None = None, implementation: str = "cudnn") -> jax.Array:
    """cuDNN flash attention (GPU only). GQA is native; the mask goes in as causal + key lengths when given so,
    else densely (cuDNN adds it as a bias). implementation="xla" runs the same call on any backend (tests)."""
    if causal_lengths is not None:
        out = jax.nn.dot_product_attention(q, k, v, is_causal=True, implementation=implementation,
                                           key_value_seq_lengths=causal_lengths.astype(jnp.int32))
        real = jnp.arange(q.shape[1])[None, :] < causal_lengths[:, None]
        out = jnp.where(real[:, :, None, None], out, 0)  # padding queries: unspecified, kept finite
    else:
        out = jax.nn.dot_product_attention(q, k, v, mask=None if mask is None else mask[:, None],
                                           implementation=implementation)
    return _nowhere_to_mean(out, v, mask)


def tpu_flash_attention(q: jax.Array, k: jax.Array, v: jax.Array, causal_lengths: jax.Array) -> jax.Array:
    """The Pallas TPU flash kernel for a causal + key-length mask (T == S). Tokens past a row's length form their
    own segment, so real queries see exactly their causal prefix; padding queries' outputs are unspecified."""
    from jax.experimental.pallas.ops.tpu import flash_attention as fa

    b, t, h, d = q.shape
    g = h // k.shape[2]
    segment = (jnp.arange(t)[None, :] < causal_lengths[:, None]).astype(jnp.int32)
    qh, kh, vh = (jnp.moveaxis(x, 2, 1) for x in (q, jnp.repeat(k, g, axis=2), jnp.repeat(v, g, axis=2)))
    out = fa.flash_attention(qh, kh, vh, segment_ids=fa.SegmentIds(segment, segment), causal=True,
                             sm_scale=d**-0.5)
    return jnp.moveaxis(out, 1, 2)


def one_shot_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Materialises float32 scores; a fully masked query row averages v over all S slots.

    Each KV head's G query heads x T queries form one [G*T, D] matrix, so scores and values are two plain batched
    matmuls over the KV heads, and the softmax's division is applied to the [G*T, D] output instead of the
    [G*T, S] probabilities. XLA's CPU backend runs this faster than einsums over [B, KV, G, T, S] scores at the
    batch-1 turn's shapes (tools/profile_agent.py --candidates)."""
    b, t, h, d = q.shape
    kv = k.shape[2]
    g = h // kv
    qg = q.reshape(b, t, kv, g, d).transpose(0, 2, 3, 1, 4).reshape(b, kv, g * t, d)
    scores = jnp.einsum("bkqd,bskd->bkqs", qg, k, preferred_element_type=F32) * (d**-0.5)
    if mask is not None:
        mask = jnp.broadcast_to(mask[:, None, None], (b, kv, g, t, k.shape[1])).reshape(scores.shape)
        scores = jnp.where(mask, scores, NEG_INF)
    weights = jnp.exp(scores - scores.max(axis=-1, keepdims=True))
    out = jnp.einsum("bkqs,bskd->bkqd", weights.astype(v.dtype), v, preferred_element_type=F32)
    out = (out / weights.sum(axis=-1, keepdims=True)).astype(v.dtype)
    return out.reshape(b, kv, g, t, d).transpose(0, 3, 1, 2, 4).reshape(b, t, h, d)


def blocked_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None,
                      q_block: int = Q_BLOCK, kv_block: int = KV_BLOCK) -> jax.Array:
    """`one_shot_attention`'s result with float32 scores of one [q_block, kv_block] tile at a time.

    Query blocks run in sequence (lax.map); within one, key/value blocks are folded by an online softmax
    (running max m, running sum l, rescaled float32 accumulator). A tile whose mask is all False is skipped
    (all batch rows; causal upper triangle, empty cache slots): it adds exactly 0 to every row that attends
    anywhere. Rows that attend nowhere get the one-shot path's value, the mean of v over all S slots. Each step
    is rematerialised, so under grad only the per-tile carries are saved, not the probabilities.
    """
    b, t, h, d = q.shape
    s, kv = k.shape[1], k.shape[2]
    g = h // kv
    q_block, kv_block = min(q_block, t), min(kv_block, s)
    nq, nk = -(-t // q_block), -(-s // kv_block)
    t_pad, s_pad = nq * q_block, nk * kv_block
    mask = jnp.ones((b, t, s), bool) if mask is None else jnp.broadcast_to(mask, (b, t, s))
    qg = _pad_axis(q.reshape(b, t, kv, g, d), 1, t_pad)
    k_p, v_p = _pad_axis(k, 1, s_pad), _pad_axis(v, 1, s_pad)
    mask_p = _pad_axis(_pad_axis(mask, 1, t_pad), 2, s_pad)  # padding: False
    scale = d**-0.5

    def tile(carry, j, q_i, mask_i):
        m, l, acc = carry  # [B,KV,G,Tq], [B,KV,G,Tq], [B,KV,G,Tq,D]
        k_j = jax.lax.dynamic_slice_in_dim(k_p, j * kv_block, kv_block, axis=1)
        v_j = jax.lax.dynamic_slice_in_dim(v_p, j * kv_block, kv_block, axis=1)
        mask_ij = jax.lax.dynamic_slice_in_dim(mask_i, j * kv_block, kv_block, axis=2)
        scores = jnp.einsum("btkgd,bskd->bkgts", q_i, k_j, preferred_element_type=F32) * scale
        scores = jnp.where(mask_ij[:, None, None, :, :], scores, -jnp.inf)
        # The result does not depend on the shift, so no gradient flows through the running max.
        m_new = jax.lax.stop_gradient(jnp.maximum(m, scores.max(axis=-1)))
        probs = jnp.exp(scores - m_new[..., None])
        rescale = jnp.exp(m - m_new)
        l = l * rescale + probs.sum(axis=-1)
        acc = acc * rescale[..., None] + jnp.einsum("bkgts,bskd->bkgtd", probs.astype(v.dtype), v_j,
                                                    preferred_element_type=F32)
        return m_new, l, acc

    def query_block(i):
        q_i = jax.lax.dynamic_slice_in_dim(qg, i * q_block, q_block, axis=1)
        mask_i = jax.lax.dynamic_slice_in_dim(mask_p, i * q_block, q_block, axis=1)

        def step(carry, j):
            attends = jax.lax.dynamic_slice_in_dim(mask_i, j * kv_block, kv_block, axis=2).any()
            carry = jax.lax.cond(attends, lambda c: tile(c, j, q_i, mask_i), lambda c: c, carry)
            return carry, None

        # Rematerialised: under grad only the carries are saved per tile, not the tile's probabilities.
        step = jax.checkpoint(step, prevent_cse=False)

        # m starts at NEG_INF (finite), so m - m_new is never inf - inf (NaN) while a row has no allowed key.
        init = (jnp.full((b, kv, g, q_block), NEG_INF, F32), jnp.zeros((b, kv, g, q_block), F32),
                jnp.zeros((b, kv, g, q_block, d), F32))
        (_, l, acc), _ = jax.lax.scan(step, init, jnp.arange(nk))
        out = acc / jnp.where(l > 0, l, 1.0)[..., None]  # l == 0 only for rows that attend nowhere
        return jnp.moveaxis(out, 3, 1), l.transpose(0, 3, 1, 2) > 0  # [B,Tq,KV,G,D], [B,Tq,KV,G]

    out, attended = jax.lax.map(query_block, jnp.arange(nq))  # [nq, B, Tq, ...]
    out = jnp.moveaxis(out, 0, 1).reshape(b, t_pad, kv, g, d)[:, :t]
    attended = jnp.moveaxis(attended, 0, 1).reshape(b, t_pad, kv, g)[:, :t]
    # One-shot softmax over all-NEG_INF scores is uniform: the mean of v over the S real slots.
    mean_v = jnp.mean(v.astype(F32), axis=1)[:, None, :, None, :]  # [B,1,KV,1,D]
    out = jnp.where(attended[..., None], out, mean_v)
    return out.astype(v.dtype).reshape(b, t, h, d)


def _pad_axis(x: jax.Array, axis: int, size: int) -> jax.Array:
    """Zero/False-pad x along axis up to size (static)."""
    extra = size - x.shape[axis]
    if extra == 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, extra)
    return jnp.pad(x, widths)


def token_blocks(fn, x: jax.Array, block: int) -> jax.Array:
    """fn applied to x [B, T, ...] in blocks of `block` tokens one after another (lax.map), for a per-token fn
    whose intermediates would not fit at once; fn(x) itself when one block holds T."""
    b, t = x.shape[:2]
    if block >= t:
        return fn(x)
    n = -(-t // block)
    blocks = _pad_axis(x, 1, n * block).reshape((b, n, block) + x.shape[2:])
    out = jax.lax.map(fn, jnp.moveaxis(blocks, 1, 0))
    return jnp.moveaxis(out, 0, 1).reshape((b, n * block) + out.shape[3:])[:, :t]


def remat_policy(name: str):
    """Checkpoint policy for the layer scan body (ModelConfig.remat)."""
    if name == "none":
        return None
    if name == "full":
        return jax.checkpoint_policies.nothing_saveable
    if name == "dots":
        return jax.checkpoint_policies.checkpoint_dots_with_no_batch_dims
    raise ValueError(f"model.remat: unknown policy {name!r}; use none, full or dots")


def scan_layers(body, carry, xs, remat: str = "none"):
    """lax.scan of body over stacked layers, or, for a tuple of per-layer trees (`unstack_layers`), the same body
    unrolled: each layer's matmuls then read their weights in place instead of a per-layer dynamic-slice copy."""
    policy = remat_policy(remat)
    if remat != "none":
        body = jax.checkpoint(body, policy=policy, prevent_cse=False)
    if not isinstance(xs, tuple):
        return jax.lax.scan(body, carry, xs)
    ys = []
    for layer_params in xs:
        carry, y = body(carry, layer_params)
        ys.append(y)
    stacked = None if all(y is None for y in ys) else jax.tree.map(lambda *a: jnp.stack(a), *ys)
    return carry, stacked


def unstack_layers(params: dict) -> dict:
    """params with every stacked `layers` subtree split into a tuple of per-layer trees (idempotent), for
    inference: inside a scan XLA copies each layer's weights out of the stack before its matmuls (at batch 1 on
    CPU that copy costs more than the matmul; tools/profile_agent.py)."""
    def split(tree):
        if not isinstance(tree, dict):
            return tree
        out = {}
        for key, value in tree.items():
            if key == "layers" and isinstance(value, dict):
                n = jax.tree.leaves(value)[0].shape[0]
                out[key] = tuple(jax.tree.map(lambda x, i=i: _layer_of(x, i), value) for i in range(n))
            else:
                out[key] = split(value)
        return out

    return split(params)


def _layer_of(x, i: int):
    if isinstance(x, jax.ShapeDtypeStruct):  # abstract params (ahead-of-time compilation, dry runs)
        return jax.ShapeDtypeStruct(x.shape[1:], x.dtype)
    return x[i]
