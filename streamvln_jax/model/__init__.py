"""The StreamVLN model (LLaVA-Video-7B-Qwen2 as StreamVLN uses it), as pure functions of (config, params)."""

from streamvln_jax.model.checkpoint import load_model_config, load_pretrained, save_pretrained
from streamvln_jax.model.kv_cache import KVCache, init_cache, invalidate, reset_rows
from streamvln_jax.model.llava import encode_frames, splice_visual
from streamvln_jax.model.params import (ParamSpec, abstract_params, count_params, host_init_params, init_params,
                                        logical_axes, param_specs)
from streamvln_jax.model.projector import bilinear_matrix, pool_2d, project, project_and_pool
from streamvln_jax.model.qwen2 import (TokenBlock, cached_forward, decoder_hidden, embed_tokens, final_norm,
                                       lm_logits, logits_from_hidden)
from streamvln_jax.model.siglip import vision_tower

__all__ = [
    "KVCache", "ParamSpec", "TokenBlock", "abstract_params", "bilinear_matrix", "cached_forward", "count_params",
    "decoder_hidden", "embed_tokens", "encode_frames", "final_norm", "host_init_params", "init_cache", "init_params",
    "invalidate",
    "lm_logits", "load_model_config", "load_pretrained", "logical_axes", "logits_from_hidden", "param_specs",
    "pool_2d", "project", "project_and_pool", "reset_rows", "save_pretrained", "splice_visual", "vision_tower",
]
