"""mlp2x_gelu projector and the 2x2 bilinear pooling (docs/streamvln_facts.md, "Projector and pooling").

Order matters: projector on all patches first, then pooling (GELU does not commute with pooling).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from streamvln_jax.config import ModelConfig
from streamvln_jax.model.layers import dense


@functools.lru_cache(maxsize=None)
def bilinear_matrix(size_in: int, size_out: int) -> np.ndarray:
    """[size_out, size_in] weights of F.interpolate(mode="bilinear", align_corners=False, antialias=False).

    src = max(0, (dst + 0.5) * in/out - 0.5), linear between floor(src) and floor(src)+1
    (docs/streamvln_facts.md, "Projector and pooling").
    """
    w = np.zeros((size_out, size_in), np.float64)
    scale = size_in / size_out
    for dst in range(size_out):
        src = max(0.0, (dst + 0.5) * scale - 0.5)
        i0 = min(int(math.floor(src)), size_in - 1)
        i1 = min(i0 + 1, size_in - 1)
        frac = src - i0
        w[dst, i0] += 1.0 - frac
        w[dst, i1] += frac
    return w.astype(np.float32)


def project(cfg: ModelConfig, params: dict, feats: jax.Array) -> jax.Array:
    pp = params["projector"]
    h = jax.nn.gelu(dense(feats, pp["fc1_kernel"], pp["fc1_bias"]), approximate=False)  # nn.GELU(): exact erf
    return dense(h, pp["fc2_kernel"], pp["fc2_bias"])


def pool_2d(cfg: ModelConfig, feats: jax.Array) -> jax.Array:
    """[N, g*g, C] -> [N, ceil(g/2)^2, C], separable bilinear resize W X W^T, row-major output."""
    n, p, c = feats.shape
    g = cfg.vision.grid
    w = jnp.asarray(bilinear_matrix(g, cfg.pooled_grid))
    x = feats.reshape(n, g, g, c)
    y = jnp.einsum("oh,nhwc,pw->nopc", w, x.astype(jnp.float32), w)
    return y.reshape(n, cfg.tokens_per_frame, c).astype(feats.dtype)


def project_and_pool(cfg: ModelConfig, params: dict, feats: jax.Array) -> jax.Array:
    return pool_2d(cfg, project(cfg, params, feats))
