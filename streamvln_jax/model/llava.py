"""The LLaVA-Video glue: frames -> visual tokens, spliced into the token embeddings by a gather
(the host reserves the slots, the device fills them; no data-dependent shapes)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.config import ModelConfig
from streamvln_jax.model.projector import project_and_pool
from streamvln_jax.model.siglip import vision_tower


# SigLIP's input for each byte value as transformers' image processor computes it (docs/streamvln_facts.md, "Image
# preprocessing"): x * (1/255) in float64, cast to float32, then (x - 0.5) / 0.5 in float32. A 256-entry table
# makes training and inference bit-identical on every backend (XLA may rewrite or fuse the arithmetic differently
# in each program it compiles).
PIXEL_VALUES = ((np.arange(256) * (1 / 255)).astype(np.float32) - np.float32(0.5)) / np.float32(0.5)


def normalize_pixels(pixels):
    """uint8 pixels -> float32 in [-1, 1] by PIXEL_VALUES; NumPy in, NumPy out; JAX in, JAX out."""
    if isinstance(pixels, np.ndarray):
        return PIXEL_VALUES[pixels]
    return jnp.asarray(PIXEL_VALUES)[pixels]


def encode_frames(cfg: ModelConfig, params: dict, pixels: jax.Array) -> jax.Array:
    """pixels uint8 [N, S, S, 3] (normalised here, the one place) -> visual tokens [N, tokens_per_frame, hidden].
    Float pixels are taken as SigLIP input already in [-1, 1] (the parity tests feed the reference's own input).

    Tower -> projector on all patches -> 2x2 bilinear pooling (docs/streamvln_facts.md, "Model data path")."""
    if pixels.dtype == jnp.uint8:
        pixels = normalize_pixels(pixels)
    return project_and_pool(cfg, params, vision_tower(cfg, params, pixels))


def splice_visual(embeds: jax.Array, visual: jax.Array, visual_index: jax.Array) -> jax.Array:
    """Replace placeholder slots by visual tokens.

    embeds [B, T, D]; visual [B, M, D] (each row's visual tokens, frame-major); visual_index int [B, T]: index into
    visual for placeholder slots, -1 for text."""
    gathered = jnp.take_along_axis(visual, jnp.maximum(visual_index, 0)[..., None], axis=1)
    return jnp.where((visual_index >= 0)[..., None], gathered.astype(embeds.dtype), embeds)
