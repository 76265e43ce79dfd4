"""Model parity against transformers' PyTorch modules on random weights (float32).

Tolerances are relative errors ||ours - ref|| / ||ref||, recorded per test (goal <= 1e-4)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from streamvln_jax.config import LLMConfig, ModelConfig, VisionConfig
from streamvln_jax.convert.mapping import params_from_state_dict
from streamvln_jax import model as M
from streamvln_jax.model.qwen2 import TokenBlock
from torch_reference import Reference, rel_err

TOL = 1e-4

# 384 px / 14 px patches -> the real 27x27 grid and 14x14 = 196 pooled tokens; small widths.
CFG = ModelConfig(
    vision=VisionConfig(hidden_size=48, intermediate_size=96, num_layers=2, num_heads=4, patch_size=14,
                        image_size=384),
    llm=LLMConfig(hidden_size=64, intermediate_size=160, num_layers=2, num_heads=4, num_kv_heads=2, head_dim=16,
                  vocab_size=512, rope_theta=10000.0),
    dtype="float32", param_dtype="float32")


@pytest.fixture(scope="module")
def ref():
    return Reference(CFG, seed=0)


@pytest.fixture(scope="module")
def params(ref):
    return jax.tree.map(jnp.asarray, params_from_state_dict(CFG, ref.state_dict()))


def _pixels(n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, 384, 384, 3)).astype(np.float32)


def test_bilinear_matrix_matches_torch_interpolate():
    for g in (27, 8, 5):
        x = np.random.default_rng(g).normal(size=(2, 3, g, g)).astype(np.float32)
        out = -(-g // 2)
        expected = F.interpolate(torch.from_numpy(x), size=[out, out], mode="bilinear").numpy()
        w = M.bilinear_matrix(g, out)
        ours = np.einsum("oh,nchw,pw->ncop", w, x, w)
        assert np.abs(ours - expected).max() < 1e-5


def test_bilinear_weights_27_to_14_match_reference_table():
    # docs/streamvln_facts.md, "Projector and pooling": (index, fractional weight) for output 0, 7 and 13.
    w = M.bilinear_matrix(27, 14)
    assert w[0, 0] == pytest.approx(1 - 0.4643, abs=1e-4) and w[0, 1] == pytest.approx(0.4643, abs=1e-4)
    assert w[7, 13] == pytest.approx(1 - 0.9643, abs=1e-4) and w[7, 14] == pytest.approx(0.9643, abs=1e-4)
    assert w[13, 25] == pytest.approx(1 - 0.5357, abs=1e-4)
    assert np.allclose(w.sum(1), 1.0)


def test_siglip_hidden_states(ref, params):
    pixels = _pixels(2)
    ours = jax.jit(lambda p, x: M.vision_tower(CFG, p, x))(params, pixels)
    err = rel_err(ours, ref.vision_hidden(pixels))
    assert ours.shape == (2, 729, 48)
    assert err < TOL, err


def test_projector_and_pooling(ref, params):
    pixels = _pixels(2, seed=1)
    ours = jax.jit(lambda p, x: M.encode_frames(CFG, p, x))(params, pixels)
    assert ours.shape == (2, 196, 64)
    err = rel_err(ours, ref.encode_frames(pixels))
    assert err < TOL, err


def test_qwen2_logits_long_sequence_with_padding(ref, params):
    rng = np.random.default_rng(2)
    embeds = rng.normal(size=(2, 520, 64)).astype(np.float32)
    mask = np.ones((2, 520), bool)
    mask[1, 400:] = False  # right padding on row 1
    ours = jax.jit(lambda p, e, m: M.lm_logits(CFG, p, e, m))(params, embeds, mask)
    expected = ref.logits(embeds, mask)
    assert ours.dtype == jnp.float32
    err0 = rel_err(ours[0], expected[0])
    err1 = rel_err(ours[1, :400], expected[1, :400])
    assert err0 < TOL and err1 < TOL, (err0, err1)


def test_embed_tokens(ref, params):
    ids = np.array([[0, 5, 511, 7]], np.int32)
    assert rel_err(M.embed_tokens(CFG, params, ids), ref.embed(ids)) < 1e-7


def _chunked(params, embeds, chunks_per_row, capacity=640):
    """Prefill rows chunk by chunk (rows of different lengths per call), then return per-token hidden states."""
    b, t, d = embeds.shape
    cache = M.init_cache(CFG, b, capacity)
    outs = np.zeros((b, t, d), np.float32)
    starts = np.zeros(b, int)
    step = jax.jit(lambda p, c, e, pos, val, n: M.cached_forward(CFG, p, c, TokenBlock(e, pos, val, n)))
    for sizes in zip(*chunks_per_row):
        width = max(sizes)
        e = np.zeros((b, width, d), np.float32)
        pos = np.zeros((b, width), np.int32)
        val = np.zeros((b, width), bool)
        for r, n in enumerate(sizes):
            e[r, :n] = embeds[r, starts[r]:starts[r] + n]
            pos[r, :n] = np.arange(starts[r], starts[r] + n)
            val[r, :n] = True
        hidden, cache = step(params, cache, e, pos, val, np.array(sizes, np.int32))
        for r, n in enumerate(sizes):
            outs[r, starts[r]:starts[r] + n] = np.asarray(hidden[r, :n])
        starts += np.array(sizes)
    return outs, cache


def test_cached_prefill_and_decode_equal_full_forward(params):
    rng = np.random.default_rng(3)
    embeds = rng.normal(size=(2, 530, 64)).astype(np.float32)
    # Row 0: prefill 300, then 200, then 30 one-token decodes; row 1: 10, 490, then decodes. Rows differ in length.
    chunks = [[300, 200] + [1] * 30, [10, 490] + [1] * 30]
    outs, cache = _chunked(params, embeds, chunks)
    full = M.decoder_hidden(CFG, params, embeds)
    err = rel_err(outs, full)
    assert err < TOL, err
    assert np.array_equal(np.asarray(cache.length), [530, 530]) and not np.asarray(cache.overflow).any()


def test_invalidated_slots_equal_removed_tokens(params):
    rng = np.random.default_rng(4)
    embeds = rng.normal(size=(1, 200, 64)).astype(np.float32)
    drop = np.zeros(200, bool)
    drop[rng.choice(150, 40, replace=False)] = True
    # Cached: prefill 150 tokens, invalidate the dropped ones, then prefill the last 50.
    _, cache = _chunked(params, embeds[:, :150], [[150]], capacity=256)
    cache = M.invalidate(cache, jnp.asarray(np.pad(drop[:150], (0, 106)))[None])
    e = embeds[:, 150:]
    pos = np.arange(150, 200, dtype=np.int32)[None]
    block = TokenBlock(e, pos, np.ones((1, 50), bool), np.array([50], np.int32))
    hidden, _ = M.cached_forward(CFG, params, cache, block)
    # Reference: the same sequence with the dropped tokens removed, original positions kept.
    keep = ~drop
    full = M.decoder_hidden(CFG, params, embeds[:, keep], positions=jnp.asarray(np.nonzero(keep)[0][None], jnp.int32))
    n_kept_prefix = int(keep[:150].sum())
    err = rel_err(hidden, full[:, n_kept_prefix:])
    assert err < TOL, err


def test_cache_capacity_guard(params):
    cache = M.init_cache(CFG, 1, 16)
    e = np.zeros((1, 20, 64), np.float32)
    block = TokenBlock(e, np.arange(20, dtype=np.int32)[None], np.ones((1, 20), bool), np.array([20], np.int32))
    _, cache = M.cached_forward(CFG, params, cache, block)
    assert bool(cache.overflow[0]) and int(cache.length[0]) == 16
    # Slot 0 is not overwritten by the tokens beyond the capacity (no silent clamping).
    assert int(cache.pos[0, 0]) == 0 and int(cache.pos[0, 15]) == 15


def test_bfloat16_argmax_agrees_with_float32(params):
    rng = np.random.default_rng(5)
    ids = rng.integers(0, 512, (2, 256)).astype(np.int32)
    cfg16 = dataclasses.replace(CFG, dtype="bfloat16", param_dtype="bfloat16")
    p16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    f32 = M.lm_logits(CFG, params, M.embed_tokens(CFG, params, ids))
    b16 = M.lm_logits(cfg16, p16, M.embed_tokens(cfg16, p16, ids))
    assert b16.dtype == jnp.float32
    agree = float(jnp.mean(jnp.argmax(f32, -1) == jnp.argmax(b16, -1)))
    assert agree >= 0.95, agree  # recorded tolerance: >= 95% of positions
