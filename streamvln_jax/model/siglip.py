"""SigLIP vision tower as LLaVA-Video uses it (docs/streamvln_facts.md, "Vision tower"): patch conv, learned positions,
pre-LN encoder with tanh GELU, output of the last kept layer (no post-layernorm, no head)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from streamvln_jax.config import ModelConfig
from streamvln_jax.model.layers import attention, dense, layer_norm, scan_layers


def patchify(pixels: jax.Array, patch: int) -> jax.Array:
    """[N, H, W, 3] -> [N, (H/p)*(W/p), p*p*3], patches row-major, each flattened (ph, pw, c) like HWIO."""
    n, h, w, c = pixels.shape
    gh, gw = h // patch, w // patch
    x = pixels[:, : gh * patch, : gw * patch].reshape(n, gh, patch, gw, patch, c)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(n, gh * gw, patch * patch * c)


def _encoder_layer(cfg: ModelConfig, x: jax.Array, lp: dict) -> jax.Array:
    eps = cfg.vision.layer_norm_eps
    h = layer_norm(x, lp["ln1_scale"], lp["ln1_bias"], eps)
    q = jnp.einsum("bsd,dhk->bshk", h, lp["q_kernel"].astype(h.dtype)) + lp["q_bias"].astype(h.dtype)
    k = jnp.einsum("bsd,dhk->bshk", h, lp["k_kernel"].astype(h.dtype)) + lp["k_bias"].astype(h.dtype)
    v = jnp.einsum("bsd,dhk->bshk", h, lp["v_kernel"].astype(h.dtype)) + lp["v_bias"].astype(h.dtype)
    o = attention(q, k, v, mask=None)
    x = x + jnp.einsum("bshk,hkd->bsd", o, lp["o_kernel"].astype(o.dtype)) + lp["o_bias"].astype(x.dtype)
    h = layer_norm(x, lp["ln2_scale"], lp["ln2_bias"], eps)
    h = jax.nn.gelu(dense(h, lp["fc1_kernel"], lp["fc1_bias"]), approximate=True)  # gelu_pytorch_tanh
    return x + dense(h, lp["fc2_kernel"], lp["fc2_bias"])


def vision_tower(cfg: ModelConfig, params: dict, pixels: jax.Array) -> jax.Array:
    """pixels float [N, S, S, 3] normalised to [-1, 1] -> patch features [N, num_patches, vision_hidden]."""
    vp = params["vision"]
    dtype = jnp.dtype(cfg.dtype)
    p = cfg.vision.patch_size
    patches = patchify(pixels.astype(dtype), p)
    x = dense(patches, vp["patch_kernel"].reshape(p * p * 3, -1), vp["patch_bias"])
    x = x + vp["pos_embed"].astype(dtype)[None, : x.shape[1]]

    def body(x, lp):
        return _encoder_layer(cfg, x, lp), None

    x, _ = scan_layers(body, x, vp["layers"], cfg.remat)
    return x
