"""The batch-1 inference paths: per-layer weights (unrolled layers) and attention over a bucketed cache prefix give
what the stacked scan over every cache slot gives (tools/profile_agent.py measures why they exist)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from streamvln_jax.config import load_config
from streamvln_jax.model import kv_cache as kvc
from streamvln_jax.model.layers import unstack_layers
from streamvln_jax.model.llava import encode_frames
from streamvln_jax.model.qwen2 import TokenBlock, cached_forward, decoder_hidden
from streamvln_jax.model.params import host_init_params

CFG = load_config("configs/tiny.yaml")
TOL = 1e-5


@pytest.fixture(scope="module")
def params():
    return jax.device_put(host_init_params(CFG.model, 0, "float32", 0.1))


def test_unstack_layers_splits_every_stack_once(params):
    flat = unstack_layers(params)
    for part in ("llm", "vision"):
        layers = flat[part]["layers"]
        assert isinstance(layers, tuple) and len(layers) == getattr(CFG.model, part).num_layers
        for i, lp in enumerate(layers):
            for key, x in lp.items():
                np.testing.assert_array_equal(x, params[part]["layers"][key][i])
    assert jax.tree.structure(unstack_layers(flat)) == jax.tree.structure(flat)  # idempotent
    abstract = unstack_layers(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params))
    assert abstract["llm"]["layers"][0]["q_kernel"].shape == params["llm"]["layers"]["q_kernel"].shape[1:]


def test_unrolled_layers_equal_the_scan(params):
    flat = unstack_layers(params)
    rng = np.random.default_rng(0)
    embeds = jnp.asarray(rng.standard_normal((2, 12, CFG.model.llm.hidden_size)), jnp.float32)
    mask = jnp.arange(12)[None] < jnp.array([[12], [7]])
    scanned = jax.jit(lambda p: decoder_hidden(CFG.model, p, embeds, mask))(params)
    unrolled = jax.jit(lambda p: decoder_hidden(CFG.model, p, embeds, mask))(flat)
    np.testing.assert_allclose(unrolled, scanned, atol=TOL, rtol=TOL)
    pixels = jnp.asarray(rng.integers(0, 256, (1, 112, 112, 3)), jnp.uint8)
    np.testing.assert_allclose(encode_frames(CFG.model, flat, pixels), encode_frames(CFG.model, params, pixels),
                               atol=TOL, rtol=TOL)


@functools.partial(jax.jit, static_argnames="buckets")
def _chunk(params, cache, chunk, pos, token_valid, real, buckets, keep=None):
    return cached_forward(CFG.model, params, cache, TokenBlock(chunk, pos, token_valid, real), slot_buckets=buckets,
                          keep=keep)


def _filled_cache(params, counts, cap, seed):
    """A cache whose rows hold counts[b] random tokens (the rest never valid)."""
    rng = np.random.default_rng(seed)
    d, b = CFG.model.llm.hidden_size, counts.shape[0]
    fill = jnp.asarray(rng.standard_normal((b, cap, d)), jnp.float32)
    positions = jnp.broadcast_to(jnp.arange(cap, dtype=jnp.int32), (b, cap))
    valid = jnp.arange(cap)[None] < counts[:, None]
    _, cache = _chunk(params, kvc.init_cache(CFG.model, b, cap), fill, positions, valid, counts, None)
    return dataclasses.replace(cache, length=counts)


def test_attention_over_a_cache_prefix_equals_all_slots(params):
    """Rows filled to different lengths, a chunk with padding: the real tokens' hidden states and the cache are the
    same whichever prefix bucket the longest row lands in (5 + 8 -> 32, 40 + 8 -> 64, 100 + 8 -> 128 slots)."""
    cap, d, t = 128, CFG.model.llm.hidden_size, 8
    for filled in (5, 40, 100):
        rng = np.random.default_rng(filled)
        counts = jnp.array([filled, filled // 2], jnp.int32)
        cache = _filled_cache(params, counts, cap, filled)
        chunk = jnp.asarray(rng.standard_normal((2, t, d)), jnp.float32)
        real = jnp.array([t, 3], jnp.int32)
        pos = counts[:, None] + jnp.arange(t, dtype=jnp.int32)[None]
        token_valid = jnp.arange(t)[None] < real[:, None]
        full_h, full_c = _chunk(params, cache, chunk, pos, token_valid, real, None)
        for buckets in ((32, 64, 96, 128), (128,)):
            h, c = _chunk(params, cache, chunk, pos, token_valid, real, buckets)
            for row in range(2):
                np.testing.assert_allclose(h[row, :int(real[row])], full_h[row, :int(real[row])], atol=TOL, rtol=TOL)
            for name in ("pos", "valid", "length", "overflow"):
                np.testing.assert_array_equal(getattr(c, name), getattr(full_c, name))
            valid = np.asarray(c.valid)  # K/V of padding slots come from padding queries, which may differ
            for name in ("k", "v"):
                np.testing.assert_allclose(np.asarray(getattr(c, name))[:, valid],
                                           np.asarray(getattr(full_c, name))[:, valid], atol=TOL, rtol=TOL)
    with pytest.raises(ValueError, match="slot_buckets"):
        _chunk(params, cache, chunk, pos, token_valid, real, (32, 64))


def test_keep_one_token_equals_every_token_through_the_last_layer(params):
    """cached_forward(keep=...) runs the last layer's attention and MLP for one token per row (stacked layers: a
    cond in the scan; per-layer: unrolled): that token's hidden state and the whole cache equal the every-token
    forward's. Shapes as above, so the every-token programs are already compiled."""
    cap, d, t, buckets = 128, CFG.model.llm.hidden_size, 8, (32, 64, 96, 128)
    counts = jnp.array([40, 20], jnp.int32)
    chunk = jnp.asarray(np.random.default_rng(2).standard_normal((2, t, d)), jnp.float32)
    real = jnp.array([t, 3], jnp.int32)
    pos = counts[:, None] + jnp.arange(t, dtype=jnp.int32)[None]
    token_valid = jnp.arange(t)[None] < real[:, None]
    keep = jnp.array([t - 1, 1], jnp.int32)
    for p in (params, unstack_layers(params)):
        cache = _filled_cache(p, counts, cap, 1)
        full_h, full_c = _chunk(p, cache, chunk, pos, token_valid, real, buckets)
        h, c = _chunk(p, cache, chunk, pos, token_valid, real, buckets, keep)
        assert h.shape == (2, 1, d)
        np.testing.assert_allclose(h[:, 0], full_h[jnp.arange(2), keep], atol=TOL, rtol=TOL)
        for a, b in zip(jax.tree.leaves(c), jax.tree.leaves(full_c)):
            np.testing.assert_array_equal(a, b)
