"""One declaration per parameter: shape, logical axes and initialiser.

The params pytree is a nested dict of arrays. Its paths are shared by the converter (convert/), the sharding
rules (streamvln_jax/sharding.py) and the optimizer (per-part learning rates key on the top-level names
`vision`, `projector`, `llm`). Layers are stacked on a leading `layers` axis and applied with `lax.scan`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.config import ModelConfig


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    shape: tuple[int, ...]
    axes: tuple[str | None, ...]  # logical axis names, one per dim
    init: str = "normal"  # normal | zeros | ones


def _layer(n: int, spec: ParamSpec) -> ParamSpec:
    return ParamSpec((n, *spec.shape), ("layers", *spec.axes), spec.init)


def vision_specs(cfg: ModelConfig) -> dict:
    v = cfg.vision
    d, f, h, hd, p = v.hidden_size, v.intermediate_size, v.num_heads, v.head_dim, v.patch_size
    per_layer = {
        "ln1_scale": ParamSpec((d,), ("embed",), "ones"),
        "ln1_bias": ParamSpec((d,), ("embed",), "zeros"),
        "q_kernel": ParamSpec((d, h, hd), ("embed", "heads", "head_dim")),
        "q_bias": ParamSpec((h, hd), ("heads", "head_dim"), "zeros"),
        "k_kernel": ParamSpec((d, h, hd), ("embed", "heads", "head_dim")),
        "k_bias": ParamSpec((h, hd), ("heads", "head_dim"), "zeros"),
        "v_kernel": ParamSpec((d, h, hd), ("embed", "heads", "head_dim")),
        "v_bias": ParamSpec((h, hd), ("heads", "head_dim"), "zeros"),
        "o_kernel": ParamSpec((h, hd, d), ("heads", "head_dim", "embed")),
        "o_bias": ParamSpec((d,), ("embed",), "zeros"),
        "ln2_scale": ParamSpec((d,), ("embed",), "ones"),
        "ln2_bias": ParamSpec((d,), ("embed",), "zeros"),
        "fc1_kernel": ParamSpec((d, f), ("embed", "mlp")),
        "fc1_bias": ParamSpec((f,), ("mlp",), "zeros"),
        "fc2_kernel": ParamSpec((f, d), ("mlp", "embed")),
        "fc2_bias": ParamSpec((d,), ("embed",), "zeros"),
    }
    return {
        # HWIO, as the converter writes it from torch's OIHW (docs/streamvln_facts.md, "Checkpoint layouts").
        "patch_kernel": ParamSpec((p, p, 3, d), (None, None, None, "embed")),
        "patch_bias": ParamSpec((d,), ("embed",), "zeros"),
        "pos_embed": ParamSpec((v.num_patches, d), (None, "embed")),
        "layers": {k: _layer(v.num_layers, s) for k, s in per_layer.items()},
    }


def projector_specs(cfg: ModelConfig) -> dict:
    dv, d = cfg.vision.hidden_size, cfg.llm.hidden_size
    return {
        "fc1_kernel": ParamSpec((dv, d), (None, "embed")),
        "fc1_bias": ParamSpec((d,), ("embed",), "zeros"),
        "fc2_kernel": ParamSpec((d, d), ("mlp", "embed")),
        "fc2_bias": ParamSpec((d,), ("embed",), "zeros"),
    }


def llm_specs(cfg: ModelConfig) -> dict:
    c = cfg.llm
    d, f, h, kv, hd = c.hidden_size, c.intermediate_size, c.num_heads, c.num_kv_heads, c.head_dim
    per_layer = {
        "input_norm": ParamSpec((d,), ("embed",), "ones"),
        "q_kernel": ParamSpec((d, h, hd), ("embed", "heads", "head_dim")),
        "q_bias": ParamSpec((h, hd), ("heads", "head_dim"), "zeros"),
        "k_kernel": ParamSpec((d, kv, hd), ("embed", "kv_heads", "head_dim")),
        "k_bias": ParamSpec((kv, hd), ("kv_heads", "head_dim"), "zeros"),
        "v_kernel": ParamSpec((d, kv, hd), ("embed", "kv_heads", "head_dim")),
        "v_bias": ParamSpec((kv, hd), ("kv_heads", "head_dim"), "zeros"),
        "o_kernel": ParamSpec((h, hd, d), ("heads", "head_dim", "embed")),
        "post_norm": ParamSpec((d,), ("embed",), "ones"),
        "gate_kernel": ParamSpec((d, f), ("embed", "mlp")),
        "up_kernel": ParamSpec((d, f), ("embed", "mlp")),
        "down_kernel": ParamSpec((f, d), ("mlp", "embed")),
    }
    return {
        "embed": ParamSpec((c.vocab_size, d), ("vocab", "embed")),
        "layers": {k: _layer(c.num_layers, s) for k, s in per_layer.items()},
        "final_norm": ParamSpec((d,), ("embed",), "ones"),
        # untied (docs/streamvln_facts.md, "Qwen2 language model")
        "lm_head": ParamSpec((d, c.vocab_size), ("embed", "vocab")),
    }


def param_specs(cfg: ModelConfig) -> dict:
    return {"vision": vision_specs(cfg), "projector": projector_specs(cfg), "llm": llm_specs(cfg)}


def _is_spec(x: Any) -> bool:
    return isinstance(x, ParamSpec)


def map_specs(fn, specs: dict) -> Any:
    return jax.tree.map(fn, specs, is_leaf=_is_spec)


def abstract_params(cfg: ModelConfig, dtype: str | None = None) -> dict:
    dt = jnp.dtype(dtype or cfg.param_dtype)
    return map_specs(lambda s: jax.ShapeDtypeStruct(s.shape, dt), param_specs(cfg))


def logical_axes(cfg: ModelConfig) -> dict:
    return map_specs(lambda s: s.axes, param_specs(cfg))


def _initialised(cfg: ModelConfig, dtype, scale: float, normal, full) -> dict:
    """Every parameter of `cfg`: `full(shape, 0 or 1, dtype)` where its spec says zeros / ones, else
    scale * normal(i, shape) (float32 draws for the i-th leaf) cast to `dtype`."""
    leaves, treedef = jax.tree.flatten(param_specs(cfg), is_leaf=_is_spec)

    def make(i: int, spec: ParamSpec):
        if spec.init in ("zeros", "ones"):
            return full(spec.shape, float(spec.init == "ones"), dtype)
        return (scale * normal(i, spec.shape)).astype(dtype)

    return jax.tree.unflatten(treedef, [make(i, s) for i, s in enumerate(leaves)])


def init_params(cfg: ModelConfig, key: jax.Array, dtype: str | None = None, scale: float = 0.02) -> dict:
    """Random params (normal * scale for matrices) drawn with jax.random from `key`, on the device: jit it to
    initialise a model too large for the host."""
    keys = jax.random.split(key, len(jax.tree.leaves(param_specs(cfg), is_leaf=_is_spec)))
    return _initialised(cfg, jnp.dtype(dtype or cfg.param_dtype), scale,
                        lambda i, shape: jax.random.normal(keys[i], shape, jnp.float32), jnp.full)


def host_init_params(cfg: ModelConfig, seed: int = 0, dtype: str | None = None, scale: float = 0.02) -> dict:
    """`init_params`' distribution drawn with NumPy from `seed`: the same on every process, and no RNG kernel
    compiled per parameter shape (seconds each on CPU). For training from scratch, tests and tools/."""
    rng = np.random.default_rng(seed)
    return _initialised(cfg, jnp.dtype(dtype or cfg.param_dtype), scale,
                        lambda i, shape: rng.standard_normal(shape, np.float32), np.full)


def count_params(params: Any) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
