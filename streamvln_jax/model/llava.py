"""The LLaVA-Video glue: frames -> visual tokens, spliced into the token embeddings by a gather
(DESIGN principle 4: the host reserves the slots, the device fills them; no data-dependent shapes)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from streamvln_jax.config import ModelConfig
from streamvln_jax.model.projector import project_and_pool
from streamvln_jax.model.siglip import vision_tower


def encode_frames(cfg: ModelConfig, params: dict, pixels: jax.Array) -> jax.Array:
    """pixels float32 [N, S, S, 3] normalised to [-1, 1] -> visual tokens [N, tokens_per_frame, hidden].

    Tower -> projector on all patches -> 2x2 bilinear pooling (REFERENCE Part I §1)."""
    return project_and_pool(cfg, params, vision_tower(cfg, params, pixels))


def splice_visual(embeds: jax.Array, visual: jax.Array, visual_index: jax.Array) -> jax.Array:
    """Replace placeholder slots by visual tokens.

    embeds [B, T, D]; visual [B, M, D] (each row's visual tokens, frame-major); visual_index int [B, T]: index into
    visual for placeholder slots, -1 for text."""
    gathered = jnp.take_along_axis(visual, jnp.maximum(visual_index, 0)[..., None], axis=1)
    return jnp.where((visual_index >= 0)[..., None], gathered.astype(embeds.dtype), embeds)
