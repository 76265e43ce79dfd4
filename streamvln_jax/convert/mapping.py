"""The mapping from PyTorch checkpoint names to our params tree (docs/convert.md lists the layouts).

The canonical source names are the LLaVA / StreamVLN layout; every transformers LlavaOnevision layout is
renamed to it first, by plain prefix replacement. Each `Target` lists the source tensor of every stacked layer
and the transform from torch's layout ([out, in] Linear, OIHW conv) to ours.
"""

from __future__ import annotations

import dataclasses
import difflib

import numpy as np

from streamvln_jax.config import ModelConfig

VISION_PREFIX = "model.vision_tower.vision_tower.vision_model."
_SIGLIP_PARTS = ("embeddings.", "encoder.", "post_layernorm.")  # SiglipVisionModel's children in transformers 5


def _hf_prefixes(vision: str, projector: str, llm: str, lm_head: str, newline: str) -> list[tuple[str, str]]:
    """(their prefix, LLaVA prefix) pairs of a LlavaOnevision layout. `vision` ends where SigLIP's own module
    names begin (`vision_model.` in transformers 4, nothing in 5)."""
    pairs = [(vision + part, VISION_PREFIX + part) for part in _SIGLIP_PARTS]
    pairs += [(projector + "linear_1.", "model.mm_projector.0."), (projector + "linear_2.", "model.mm_projector.2.")]
    return pairs + [(llm, "model."), (lm_head, "lm_head."), (newline, "model.image_newline")]


# layout -> (their prefix, LLaVA prefix); a name matching none of its layout's prefixes is kept as it is.
PREFIXES: dict[str, list[tuple[str, str]]] = {
    # StreamVLN / LLaVA-Video release (LlavaQwenForCausalLM.save_pretrained)
    "llava": [(p, p) for p in (VISION_PREFIX, "model.mm_projector.", "model.embed_tokens.", "model.layers.",
                                "model.norm.", "lm_head.", "model.image_newline")],
    # llava-hf hub files and transformers 4.x save_pretrained (4.52+ reverts its in-memory names on save)
    "hf_legacy": _hf_prefixes("vision_tower.vision_model.", "multi_modal_projector.", "language_model.model.",
                              "language_model.lm_head.", "image_newline"),
    # transformers 5 save_pretrained: legacy names, but SigLIP without its `vision_model.` level
    "hf5": _hf_prefixes("vision_tower.", "multi_modal_projector.", "language_model.model.",
                        "language_model.lm_head.", "image_newline"),
    # model.state_dict() of transformers 4.52-4.57, saved with safetensors directly
    "hf4_state_dict": _hf_prefixes("model.vision_tower.vision_model.", "model.multi_modal_projector.",
                                   "model.language_model.", "lm_head.", "model.image_newline"),
    # model.state_dict() of transformers 5
    "hf5_state_dict": _hf_prefixes("model.vision_tower.", "model.multi_modal_projector.", "model.language_model.",
                                   "lm_head.", "model.image_newline"),
}
LAYOUTS = tuple(PREFIXES)


def _match(name: str, layout: str) -> tuple[str, str] | None:
    """The longest of the layout's prefixes that `name` starts with."""
    found = [pair for pair in PREFIXES[layout] if name.startswith(pair[0])]
    return max(found, key=lambda pair: len(pair[0])) if found else None


def layout_scores(keys) -> dict[str, int]:
    """How many tensor names each layout's prefixes account for."""
    keys = list(keys)
    return {layout: sum(_match(k, layout) is not None for k in keys) for layout in LAYOUTS}


def detect_layout(keys) -> str | None:
    """The layout that accounts for the most names (at least half of them); None when none does. The layouts'
    vision prefixes exclude each other, so the full layout of a checkpoint always outscores the others."""
    keys = list(keys)
    scores = layout_scores(keys)
    best = max(LAYOUTS, key=lambda layout: scores[layout])  # first of equals: a tie means the vision tower is absent
    return best if keys and 2 * scores[best] >= len(keys) else None


def _components(prefix: str, count: int) -> str:
    return ".".join(prefix.split(".")[:count])


def _module_root(prefix: str) -> str:
    """A known prefix without its last level when that level names a submodule (SigLIP parts, projector linears)."""
    for part in (*_SIGLIP_PARTS, "linear_1.", "linear_2."):
        if prefix.endswith("." + part):
            return prefix[: -len(part)]
    return prefix


def closest_prefixes(keys, count: int = 3) -> list[str]:
    """The `count` known prefixes (each with the layouts using it) most like the names no layout accounts for,
    compared component for component (`net.language_model.` is close to `model.language_model.`)."""
    unknown = [k for k in keys if not any(_match(k, layout) for layout in LAYOUTS)] or list(keys)
    known: dict[str, list[str]] = {}
    for layout in LAYOUTS:
        for theirs, _ in PREFIXES[layout]:
            root = _module_root(theirs)
            if layout not in known.setdefault(root, []):
                known[root].append(layout)

    def similarity(prefix: str) -> float:
        n = prefix.rstrip(".").count(".") + 1
        return max(difflib.SequenceMatcher(None, prefix.rstrip("."), _components(k, n)).ratio() for k in unknown)

    best = sorted(known, key=lambda prefix: (-similarity(prefix), prefix))[:count]
    return [f"{prefix} ({', '.join(known[prefix])})" for prefix in best]


def to_llava_name(name: str, layout: str) -> str:
    pair = _match(name, layout)
    return pair[1] + name[len(pair[0]):] if pair else name


@dataclasses.dataclass(frozen=True)
class Rearrange:
    """torch's layout -> ours: permute the axes, then reshape (one axis may be -1). Only moves elements, so
    `inverse` gives back the torch tensor bit for bit; the exporter uses it, the converter calls the forward."""
    axes: tuple[int, ...] | None = None  # None: keep the order
    shape: tuple[int, ...] | None = None  # None: the permuted shape

    def __call__(self, w: np.ndarray) -> np.ndarray:
        x = w if self.axes is None else np.ascontiguousarray(w.transpose(self.axes))
        return x if self.shape is None else x.reshape(self.shape)

    def inverse(self, x: np.ndarray, torch_shape: tuple[int, ...]) -> np.ndarray:
        if self.axes is None:
            return x.reshape(torch_shape)
        x = x.reshape([torch_shape[a] for a in self.axes])
        return np.ascontiguousarray(x.transpose(np.argsort(self.axes)))


@dataclasses.dataclass(frozen=True)
class Target:
    path: tuple[str, ...]  # path in the params tree
    sources: tuple[str, ...]  # LLaVA-layout names, one per stacked layer (or one)
    transform: Rearrange
    source_shape: tuple[int, ...]  # expected torch shape of each source
    stacked: bool

    def to_torch(self, value: np.ndarray) -> np.ndarray:
        """One source tensor (a layer of a stacked param, or the param) back in torch's layout."""
        return self.transform.inverse(value, self.source_shape)


def _linear(*out_shape):
    """torch Linear weight [out, in] -> kernel [in, *out_shape]."""
    return Rearrange((1, 0), (-1, *out_shape))


def _linear_in(*in_shape):
    """torch Linear weight [out, in] -> kernel [*in_shape, out] (output projections over heads)."""
    return Rearrange((1, 0), (*in_shape, -1))


def _reshape(*shape):
    return Rearrange(None, shape)


_same = Rearrange()
_transpose = Rearrange((1, 0))
_oihw_to_hwio = Rearrange((2, 3, 1, 0))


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
    """Inverse of `to_llava_name`: the name a LLaVA-layout tensor has in `layout` (writers, error messages)."""
    found = [pair for pair in PREFIXES[layout] if name.startswith(pair[1])]
    if not found:
        return name
    theirs, ours = max(found, key=lambda pair: len(pair[1]))
    return theirs + name[len(ours):]
