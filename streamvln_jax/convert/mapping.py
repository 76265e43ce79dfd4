"""The mapping from PyTorch checkpoint names to our params tree (REFERENCE Part I §2).

The canonical source names are the LLaVA / StreamVLN layout; the transformers LlavaOnevision layouts (legacy
and current) are renamed to it first. Each `Target` lists the source tensor of every stacked layer and the
transform from torch's layout ([out, in] Linear, OIHW conv) to ours.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Callable

import numpy as np

from streamvln_jax.config import ModelConfig

VISION_PREFIX = "model.vision_tower.vision_tower.vision_model."

LAYOUTS = ("llava", "onevision_legacy", "onevision")

# LlavaOnevision -> LLaVA names (REFERENCE Part I §2.2).
_RENAMES = {
    "onevision_legacy": [
        (r"^vision_tower\.vision_model\.", VISION_PREFIX),
        (r"^multi_modal_projector\.linear_1\.", "model.mm_projector.0."),
        (r"^multi_modal_projector\.linear_2\.", "model.mm_projector.2."),
        (r"^language_model\.model\.", "model."),
        (r"^language_model\.lm_head\.", "lm_head."),
        (r"^image_newline$", "model.image_newline"),
    ],
    "onevision": [
        (r"^model\.vision_tower\.vision_model\.", VISION_PREFIX),
        (r"^model\.multi_modal_projector\.linear_1\.", "model.mm_projector.0."),
        (r"^model\.multi_modal_projector\.linear_2\.", "model.mm_projector.2."),
        (r"^model\.language_model\.", "model."),
        (r"^lm_head\.", "lm_head."),
        (r"^model\.image_newline$", "model.image_newline"),
    ],
}


def detect_layout(keys) -> str | None:
    keys = set(keys)
    if any(k.startswith(VISION_PREFIX) or k.startswith("model.mm_projector.") for k in keys):
        return "llava"
    if any(k.startswith("language_model.model.") or k.startswith("multi_modal_projector.") for k in keys):
        return "onevision_legacy"
    if any(k.startswith("model.language_model.") or k.startswith("model.multi_modal_projector.") for k in keys):
        return "onevision"
    return None


def to_llava_name(name: str, layout: str) -> str:
    for pattern, repl in _RENAMES.get(layout, []):
        new, n = re.subn(pattern, repl, name)
        if n:
            return new
    return name


@dataclasses.dataclass(frozen=True)
class Target:
    path: tuple[str, ...]  # path in the params tree
    sources: tuple[str, ...]  # LLaVA-layout names, one per stacked layer (or one)
    transform: Callable[[np.ndarray], np.ndarray]
    source_shape: tuple[int, ...]  # expected torch shape of each source
    stacked: bool


def _linear(*out_shape):
    """torch Linear weight [out, in] -> kernel [in, *out_shape]."""
    return lambda w: np.ascontiguousarray(w.T).reshape(w.shape[1], *out_shape)


def _linear_in(*in_shape):
    """torch Linear weight [out, in] -> kernel [*in_shape, out] (output projections over heads)."""
    return lambda w: np.ascontiguousarray(w.T).reshape(*in_shape, w.shape[0])


def _reshape(*shape):
    return lambda b: b.reshape(*shape)


def _same(x):
    return x


def _transpose(x):
    return np.ascontiguousarray(x.T)


def _oihw_to_hwio(w):
    return np.ascontiguousarray(w.transpose(2, 3, 1, 0))


def targets(cfg: ModelConfig) -> list[Target]:
    v, c = cfg.vision, cfg.llm
    dv, fv, hv, hdv, p = v.hidden_size, v.intermediate_size, v.num_heads, v.head_dim, v.patch_size
    d, f, h, kv, hd = c.hidden_size, c.intermediate_size, c.num_heads, c.num_kv_heads, c.head_dim
    out: list[Target] = []

    def one(path, name, shape, fn=_same):
        out.append(Target(path, (name,), fn, shape, False))

    def stack(path, pattern, n, shape, fn=_same):
        out.append(Target(path, tuple(pattern.format(i=i) for i in range(n)), fn, shape, True))

    vp = VISION_PREFIX
    one(("vision", "patch_kernel"), vp + "embeddings.patch_embedding.weight", (dv, 3, p, p), _oihw_to_hwio)
    one(("vision", "patch_bias"), vp + "embeddings.patch_embedding.bias", (dv,))
    one(("vision", "pos_embed"), vp + "embeddings.position_embedding.weight", (v.num_patches, dv))
    layer = vp + "encoder.layers.{i}."
    for ours, theirs in (("ln1", "layer_norm1"), ("ln2", "layer_norm2")):
        stack(("vision", "layers", f"{ours}_scale"), layer + theirs + ".weight", v.num_layers, (dv,))
        stack(("vision", "layers", f"{ours}_bias"), layer + theirs + ".bias", v.num_layers, (dv,))
    for x in "qkv":
        stack(("vision", "layers", f"{x}_kernel"), layer + f"self_attn.{x}_proj.weight", v.num_layers, (dv, dv),
              _linear(hv, hdv))
        stack(("vision", "layers", f"{x}_bias"), layer + f"self_attn.{x}_proj.bias", v.num_layers, (dv,),
              _reshape(hv, hdv))
    stack(("vision", "layers", "o_kernel"), layer + "self_attn.out_proj.weight", v.num_layers, (dv, dv),
          _linear_in(hv, hdv))
    stack(("vision", "layers", "o_bias"), layer + "self_attn.out_proj.bias", v.num_layers, (dv,))
    stack(("vision", "layers", "fc1_kernel"), layer + "mlp.fc1.weight", v.num_layers, (fv, dv), _transpose)
    stack(("vision", "layers", "fc1_bias"), layer + "mlp.fc1.bias", v.num_layers, (fv,))
    stack(("vision", "layers", "fc2_kernel"), layer + "mlp.fc2.weight", v.num_layers, (dv, fv), _transpose)
    stack(("vision", "layers", "fc2_bias"), layer + "mlp.fc2.bias", v.num_layers, (dv,))

    one(("projector", "fc1_kernel"), "model.mm_projector.0.weight", (d, dv), _transpose)
    one(("projector", "fc1_bias"), "model.mm_projector.0.bias", (d,))
    one(("projector", "fc2_kernel"), "model.mm_projector.2.weight", (d, d), _transpose)
    one(("projector", "fc2_bias"), "model.mm_projector.2.bias", (d,))

    one(("llm", "embed"), "model.embed_tokens.weight", (c.vocab_size, d))
    layer = "model.layers.{i}."
    n = c.num_layers
    stack(("llm", "layers", "input_norm"), layer + "input_layernorm.weight", n, (d,))
    stack(("llm", "layers", "post_norm"), layer + "post_attention_layernorm.weight", n, (d,))
    for x, heads in (("q", h), ("k", kv), ("v", kv)):
        stack(("llm", "layers", f"{x}_kernel"), layer + f"self_attn.{x}_proj.weight", n, (heads * hd, d),
              _linear(heads, hd))
        stack(("llm", "layers", f"{x}_bias"), layer + f"self_attn.{x}_proj.bias", n, (heads * hd,),
              _reshape(heads, hd))
    stack(("llm", "layers", "o_kernel"), layer + "self_attn.o_proj.weight", n, (d, h * hd), _linear_in(h, hd))
    for x in ("gate", "up"):
        stack(("llm", "layers", f"{x}_kernel"), layer + f"mlp.{x}_proj.weight", n, (f, d), _transpose)
    stack(("llm", "layers", "down_kernel"), layer + "mlp.down_proj.weight", n, (d, f), _transpose)
    one(("llm", "final_norm"), "model.norm.weight", (d,))
    one(("llm", "lm_head"), "lm_head.weight", (c.vocab_size, d), _transpose)
    return out


def params_from_state_dict(cfg: ModelConfig, tensors: dict[str, np.ndarray], layout: str = "llava",
                           dtype=np.float32) -> dict:
    """Build the params tree from an in-memory state dict (tests, small models). The converter streams instead."""
    named = {to_llava_name(k, layout): v for k, v in tensors.items()}
    params: dict = {}
    for t in targets(cfg):
        arrays = [t.transform(np.asarray(named[s], dtype=np.float32)).astype(dtype) for s in t.sources]
        value = np.stack(arrays) if t.stacked else arrays[0]
        node = params
        for key in t.path[:-1]:
            node = node.setdefault(key, {})
        node[t.path[-1]] = value
    return params


def from_llava_name(name: str, layout: str) -> str:
    """Inverse of `to_llava_name`: the name a LLaVA-layout tensor has in `layout` (for error messages)."""
    pairs = [(repl, pattern.lstrip("^").rstrip("$").replace("\\.", ".")) for pattern, repl in _RENAMES.get(layout, [])]
    for llava_prefix, theirs in sorted(pairs, key=lambda p: -len(p[0])):  # longest prefix first
        if name.startswith(llava_prefix):
            return theirs + name[len(llava_prefix):]
    return name
