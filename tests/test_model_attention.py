"""Blocked (online-softmax) attention against the one-shot path and a float64 NumPy reference.

Tolerances (relative L2, ||x - ref|| / ||ref||): float32 outputs 1e-5, float32 gradients 1e-4, bfloat16
outputs 1e-2 against the float64 reference of the same bf16-rounded inputs (one bf16 rounding of the
probabilities and of the output; measured 2.0e-3 blocked, 2.4e-3 one-shot)."""

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from streamvln_jax.model import layers as L

F32_TOL, GRAD_TOL, BF16_TOL = 1e-5, 1e-4, 1e-2


def reference_attention(q, k, v, mask):
    """Plain float64 GQA softmax attention; a query row with no allowed key averages v over all slots
    (the one-shot path's uniform softmax over all-NEG_INF scores)."""
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    b, t, h, d = q.shape
    s, kv = k.shape[1], k.shape[2]
    mask = np.ones((b, t, s), bool) if mask is None else np.asarray(mask)
    out = np.zeros((b, t, h, d))
    for head in range(h):
        kh, vh = k[:, :, head // (h // kv)], v[:, :, head // (h // kv)]  # [B, S, D]
        scores = np.einsum("btd,bsd->bts", q[:, :, head], kh) / np.sqrt(d)
        scores = np.where(mask, scores, -np.inf)
        top = scores.max(-1, keepdims=True)
        weights = np.where(mask, np.exp(scores - np.where(np.isfinite(top), top, 0.0)), 0.0)
        weights = np.where(mask.any(-1, keepdims=True), weights, 1.0)  # rows attending nowhere: uniform
        out[:, :, head] = np.einsum("bts,bsd->btd", weights / weights.sum(-1, keepdims=True), vh)
    return out


def rel(x, ref):
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


def random_case(seed, b, t, s, h, kv, d, kind, dtype=jnp.float32):
    """q/k/v and a mask: 'random' (30% allowed, some rows fully masked), 'cache' (causal over the first
    filled slots of a larger cache, padding query rows masked), or 'none'."""
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=shape), dtype) for shape in ((b, t, h, d), (b, s, kv, d), (b, s, kv, d)))
    if kind == "none":
        return q, k, v, None
    if kind == "random":
        mask = rng.random((b, t, s)) < 0.3
        mask[0, [1, t // 2, t - 1]] = False  # padding rows
    else:
        filled = min(s, t + 37)
        slots, qpos = np.arange(s), filled - t + np.arange(t)
        mask = (slots < filled)[None, None, :] & (slots[None, None, :] <= qpos[None, :, None])
        mask = np.repeat(mask, b, axis=0)
        mask[-1, t - 3:] = False  # a right-padded chunk
    return q, k, v, jnp.asarray(mask)


CASES = [  # (b, t, s, h, kv, d, mask kind, q_block, kv_block)
    (2, 37, 100, 6, 2, 16, "random", 8, 16),    # GQA groups of 3, T and S not multiples of the blocks
    (1, 19, 300, 4, 1, 8, "cache", 8, 32),      # S >> T, all query heads share one KV head, empty slots skipped
    (2, 40, 40, 4, 4, 16, "none", 16, 16),      # no mask (SigLIP), MHA
    (2, 33, 65, 8, 2, 16, "cache", 64, 64),     # one query block larger than T
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"T{c[1]}-S{c[2]}-H{c[3]}-KV{c[4]}-{c[6]}")
def test_blocked_matches_one_shot_and_reference_float32(case):
    b, t, s, h, kv, d, kind, qb, kb = case
    q, k, v, mask = random_case(0, b, t, s, h, kv, d, kind)
    blocked = jax.jit(functools.partial(L.blocked_attention, q_block=qb, kv_block=kb))(q, k, v, mask)
    one_shot = jax.jit(L.one_shot_attention)(q, k, v, mask)
    expected = reference_attention(q, k, v, mask)
    assert blocked.shape == q.shape and blocked.dtype == q.dtype
    assert rel(blocked, one_shot) < F32_TOL
    assert rel(blocked, expected) < F32_TOL and rel(one_shot, expected) < F32_TOL


def test_fully_masked_rows_average_all_values_like_one_shot():
    q, k, v, mask = random_case(1, 2, 37, 100, 6, 2, 16, "random")
    blocked = np.asarray(L.blocked_attention(q, k, v, mask, q_block=8, kv_block=16))
    one_shot = np.asarray(L.one_shot_attention(q, k, v, mask))
    mean_v = np.repeat(np.asarray(v).mean(axis=1), 3, axis=1)  # [B, H, D]: KV head of each query head
    for row in (1, 18, 36):
        assert np.isfinite(blocked[0, row]).all()
        np.testing.assert_allclose(blocked[0, row], one_shot[0, row], rtol=0, atol=1e-6)
        np.testing.assert_allclose(blocked[0, row], mean_v[0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("kind", ["random", "cache"])
def test_blocked_gradients_match_one_shot(kind):
    q, k, v, mask = random_case(2, 2, 37, 100, 6, 2, 16, kind)
    probe = jnp.asarray(np.random.default_rng(3).normal(size=q.shape), jnp.float32)

    def loss(fn):
        return lambda q, k, v: jnp.sum(fn(q, k, v, mask) * probe)

    blocked = functools.partial(L.blocked_attention, q_block=8, kv_block=16)
    got = jax.jit(jax.grad(loss(blocked), argnums=(0, 1, 2)))(q, k, v)
    want = jax.grad(loss(L.one_shot_attention), argnums=(0, 1, 2))(q, k, v)
    for name, g, w in zip("qkv", got, want):
        assert np.isfinite(np.asarray(g)).all(), name
        assert rel(g, w) < GRAD_TOL, name


def test_bfloat16_within_recorded_tolerance():
    q, k, v, mask = random_case(4, 2, 37, 100, 6, 2, 16, "cache", dtype=jnp.bfloat16)
    expected = reference_attention(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), mask)
    blocked = L.blocked_attention(q, k, v, mask, q_block=8, kv_block=16)
    one_shot = L.one_shot_attention(q, k, v, mask)
    assert blocked.dtype == jnp.bfloat16
    assert rel(blocked.astype(jnp.float32), expected) < BF16_TOL
    assert rel(one_shot.astype(jnp.float32), expected) < BF16_TOL
    assert rel(blocked.astype(jnp.float32), one_shot.astype(jnp.float32)) < BF16_TOL


def test_attention_picks_path_by_static_shape():
    small = random_case(5, 1, 16, 64, 4, 2, 8, "cache")  # T*S = 1,024: one-shot
    large = random_case(5, 1, 300, 300, 4, 2, 8, "cache")  # T*S = 90,000: blocked
    assert 16 * 64 <= L.ONE_SHOT_MAX_SCORES < 300 * 300 and jax.default_backend() == "cpu"
    # Accelerators keep one-shot until the scores of the call pass the byte budget (7B window start: blocked).
    assert L.one_shot_fits(1, 300, 300, 28, "gpu") and not L.one_shot_fits(1, 1923, 4096, 28, "gpu")
    assert "scan" not in str(jax.make_jaxpr(L.attention)(*small))
    assert "scan" in str(jax.make_jaxpr(L.attention)(*large))
    np.testing.assert_array_equal(L.attention(*small), L.one_shot_attention(*small))
    assert rel(L.attention(*large), reference_attention(*large)) < F32_TOL


def test_blocked_under_batch_sharding_on_8_devices():
    devices = np.array(jax.devices()[:8])
    assert devices.size == 8, "conftest.py provides 8 fake CPU devices"
    mesh = Mesh(devices, ("data",))
    q, k, v, mask = random_case(6, 8, 37, 100, 6, 2, 16, "cache")
    rows = NamedSharding(mesh, P("data"))
    q, k, v, mask = (jax.device_put(x, rows) for x in (q, k, v, mask))
    fn = jax.jit(functools.partial(L.blocked_attention, q_block=8, kv_block=16), out_shardings=rows)
    out = fn(q, k, v, mask)
    assert out.sharding.is_equivalent_to(rows, out.ndim)
    assert rel(out, reference_attention(q, k, v, mask)) < F32_TOL


# ------------------------------------------------------------------------------------------------ entry point


def test_entry_point_choice_by_backend_dtype_and_mask(monkeypatch):
    monkeypatch.delenv(L.ATTENTION_ENV, raising=False)
    bf16, f32 = jnp.bfloat16, jnp.float32
    assert L.attention_impl(1, 16, 64, 4, 32, f32, "cpu")[0] == "one_shot"
    assert L.attention_impl(1, 300, 300, 4, 32, f32, "cpu")[0] == "blocked"
    assert L.attention_impl(32, 2115, 4096, 28, 128, bf16, "gpu")[0] == "cudnn"
    assert L.attention_impl(1, 1, 4096, 28, 128, bf16, "gpu")[0] == "cudnn"
    assert L.attention_impl(1, 1923, 4096, 28, 128, f32, "gpu")[0] == "blocked"  # cuDNN: bf16/fp16 only
    assert L.attention_impl(1, 300, 300, 28, 256, bf16, "gpu")[0] == "one_shot"  # head_dim > 128
    assert L.attention_impl(1, 2048, 2048, 28, 128, bf16, "tpu", causal_lengths=True)[0] == "tpu_flash"
    # A cache mask (or a ragged length) cannot be given to the TPU kernel: XLA paths.
    assert L.attention_impl(1, 2048, 4096, 28, 128, bf16, "tpu", causal_lengths=False)[0] == "blocked"
    assert L.attention_impl(1, 100, 100, 28, 128, bf16, "tpu", causal_lengths=True)[0] == "one_shot"
    monkeypatch.setenv(L.ATTENTION_ENV, "blocked")
    assert L.attention_impl(1, 16, 64, 4, 32, f32, "cpu") == ("blocked", f"forced by {L.ATTENTION_ENV}")
    monkeypatch.setenv(L.ATTENTION_ENV, "flash")
    with pytest.raises(ValueError, match="STREAMVLN_ATTENTION"):
        L.attention_impl(1, 16, 64, 4, 32, f32, "cpu")


def test_each_choice_is_logged_once(monkeypatch, caplog):
    monkeypatch.delenv(L.ATTENTION_ENV, raising=False)
    monkeypatch.setattr(L, "_LOGGED", set())
    # Shapes no other test traces (traces are cached per shape; the choice is made, and logged, at trace time).
    with caplog.at_level("INFO", logger=L.__name__):
        for t in (11, 12, 13):
            jax.make_jaxpr(L.attention)(*random_case(7, 1, t, 40, 4, 2, 8, "cache"))
        monkeypatch.setenv(L.ATTENTION_ENV, "blocked")
        for t in (14, 15):
            jax.make_jaxpr(L.attention)(*random_case(7, 1, t, 40, 4, 2, 8, "cache"))
    lines = [r.getMessage() for r in caplog.records if r.name == L.__name__]
    assert len(lines) == 2 and lines[0].startswith("attention: one_shot") and lines[1].startswith("attention: blocked")


@pytest.mark.parametrize("kind", ["random", "cache", "none"])
def test_fused_call_wrapper_equals_reference(kind):
    # The cuDNN path's call (dense mask as [B, 1, T, S], native GQA, rows attending nowhere -> mean of v) run
    # through XLA's implementation of the same jax.nn.dot_product_attention, which runs on the CPU.
    q, k, v, mask = random_case(8, 2, 40, 72, 6, 2, 16, kind)
    out = L.cudnn_attention(q, k, v, mask, implementation="xla")
    assert rel(out, reference_attention(q, k, v, mask)) < F32_TOL


def causal_length_case(seed, t=256, lengths=(256, 200), h=4, kv=2, d=128):
    q, k, v, _ = random_case(seed, len(lengths), t, t, h, kv, d, "none")
    i = np.arange(t)
    lens = jnp.asarray(lengths, jnp.int32)
    mask = jnp.asarray((i[None, None, :] <= i[None, :, None]) & (i[None, None, :] < np.asarray(lengths)[:, None, None]))
    real = (i[None, :] < np.asarray(lengths)[:, None])[:, :, None, None]
    return q, k, v, mask, lens, real


def test_causal_length_paths_equal_the_dense_mask_on_real_queries():
    q, k, v, mask, lens, real = causal_length_case(9)
    expected = reference_attention(q, k, v, mask) * real
    xla = L.cudnn_attention(q, k, v, mask, lens, implementation="xla")
    assert rel(np.asarray(xla) * real, expected) < F32_TOL
    import jax.experimental.pallas.tpu as pltpu

    with pltpu.force_tpu_interpret_mode():  # the Pallas TPU kernel, interpreted on the CPU
        flash = L.tpu_flash_attention(q, k, v, lens)
    assert rel(np.asarray(flash) * real, expected) < F32_TOL


def test_decoder_hidden_declares_its_causal_mask(monkeypatch):
    # decoder_hidden with default positions hands the fused kernels causal + key lengths; forcing the TPU kernel
    # (interpreted here) gives the same hidden states on the real tokens as the XLA paths.
    import jax.experimental.pallas.tpu as pltpu

    from streamvln_jax.config import load_config
    from streamvln_jax.model import decoder_hidden
    from streamvln_jax.model.params import host_init_params

    cfg = load_config("configs/tiny.yaml").model
    llm = dataclasses.replace(cfg.llm, head_dim=128, num_heads=2, num_kv_heads=1)
    cfg = dataclasses.replace(cfg, llm=llm)
    params = host_init_params(cfg, 0, "float32", 0.1)
    embeds = jax.random.normal(jax.random.key(1), (2, 128, cfg.llm.hidden_size))
    attention_mask = jnp.arange(128)[None, :] < jnp.asarray([[128], [90]])
    def hidden():  # a new function per call: each is traced (and reads the attention choice) anew
        return jax.jit(lambda p, e, m: decoder_hidden(cfg, p, e, m))(params, embeds, attention_mask)

    want = hidden()
    monkeypatch.setenv(L.ATTENTION_ENV, "tpu_flash")
    with pltpu.force_tpu_interpret_mode():
        got = hidden()
    real = np.asarray(attention_mask)[:, :, None]
    assert rel(np.asarray(got) * real, np.asarray(want) * real) < F32_TOL


# ------------------------------------------------------------------------------------------------ on the hardware


def _device(platform: str):
    try:
        return jax.devices(platform)[0]
    except RuntimeError:  # conftest.py sets JAX_PLATFORMS=cpu unless the caller set it
        return None


@pytest.mark.parametrize("platform", ["gpu", "tpu"])
def test_the_fused_kernels_on_their_hardware(platform):
    # The real cuDNN / Pallas TPU kernels, where that hardware is: run with JAX_PLATFORMS=cuda,cpu (or tpu,cpu)
    # `-k hardware`. Skipped elsewhere; the tests above run the same calls through XLA and the Pallas interpreter.
    # bf16 inputs, tolerance BF16_TOL against the float64 reference of the bf16-rounded inputs.
    device = _device(platform)
    if device is None:
        pytest.skip(f"no {platform} device here (JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS')})")
    bf16 = lambda xs: [jax.device_put(x.astype(jnp.bfloat16), device) for x in xs]  # noqa: E731
    f32 = lambda xs: [np.asarray(x.astype(jnp.float32)) for x in xs]  # noqa: E731
    q, k, v, mask, lens, real = causal_length_case(9)  # T = S = 256, head_dim 128, lengths 256 and 200
    q, k, v = bf16([q, k, v])
    expected = reference_attention(*f32([q, k, v]), mask) * real
    if platform == "gpu":
        got = L.cudnn_attention(q, k, v, jax.device_put(mask, device), jax.device_put(lens, device))
        assert rel(np.asarray(got.astype(jnp.float32)) * real, expected) < BF16_TOL
        cq, ck, cv, cmask = random_case(4, 2, 64, 300, 4, 2, 64, "cache")  # a cache mask, padded query rows
        cq, ck, cv = bf16([cq, ck, cv])
        got = L.cudnn_attention(cq, ck, cv, jax.device_put(cmask, device))
        assert rel(got.astype(jnp.float32), reference_attention(*f32([cq, ck, cv]), cmask)) < BF16_TOL
    else:
        got = L.tpu_flash_attention(q, k, v, jax.device_put(lens, device))
        assert rel(np.asarray(got.astype(jnp.float32)) * real, expected) < BF16_TOL
    if jax.default_backend() == platform:  # the entry point picks the kernel on its own backend
        impl = L.attention_impl(*q.shape[:2], k.shape[1], q.shape[2], q.shape[3], q.dtype, causal_lengths=True)[0]
        assert impl == ("cudnn" if platform == "gpu" else "tpu_flash")
