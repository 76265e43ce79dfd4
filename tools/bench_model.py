"""Model speed: prefill and decode of our JAX model against transformers (PyTorch), or the 7B shapes on a GPU.

CPU (default): the mid-size random model (Qwen2-0.5B dims, small SigLIP; convert/tiny_writer.MID), float32,
batch 1, the same weights in both frameworks. Prefill = a full causal forward over T tokens of embeddings with
the last token's logits (T = 200 and 1,900); decode = a prefill, then N single-token steps (ours: the jitted
`cached_forward` on our fixed-shape KV cache, greedy next token on device; transformers: its DynamicCache).
One frame through SigLIP + projector + pooling is timed too. Warm-up (compilation) is excluded.
Attention alone (one layer's call, Qwen2-0.5B heads, float32, batch 1): the one-shot path against the blocked
online-softmax path at the agent's window-start prefill (T = 1,864 queries over an S = 4,096-slot cache), time
and compiled temp bytes (XLA memory_analysis), forward and forward+grad.

    python tools/bench_model.py                      # CPU table, JSON to runs/bench/bench_model_cpu.json
    python tools/bench_model.py --attention-only     # just the attention table (~1 min)
    python tools/bench_model.py --gpu-7b             # 7B shapes, bf16, batch 1 and 32 (< 4 min on an H100)

--gpu-7b: random bf16 weights made on the device leaf by leaf (no host copy), prefill ms for each batch and
length, decode ms per step on a cache of --context tokens, and HBM-bandwidth utilisation
= (bytes of weights read per step + KV bytes read per step) / step time / --peak-bw.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _timed(fn, reps: int) -> float:
    """Median seconds of fn() over reps runs (fn must block until its result is ready)."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# ------------------------------------------------------------------------------------------------------
# CPU: ours vs transformers


class _OursCPU:
    """Our model's timed pieces, compiled ahead of time (lower().compile()) so no timed call compiles."""

    def __init__(self, cfg, params, prompt, decode_steps):
        import jax
        import jax.numpy as jnp

        from streamvln_jax import model as M

        self.params, self.prompt, self.decode_steps = params, jnp.asarray(prompt), decode_steps
        b, p_len, _ = prompt.shape
        self.cache0 = lambda: M.init_cache(cfg, b, p_len + decode_steps + 8)
        self.prefill = jax.jit(lambda p, e: M.logits_from_hidden(cfg, p, M.decoder_hidden(cfg, p, e)[:, -1]))
        self.encode = jax.jit(lambda p, x: M.encode_frames(cfg, p, x))

        @functools.partial(jax.jit, donate_argnums=1)  # the cache is updated in place
        def prefill_cache(p, cache, e):
            pos = jnp.broadcast_to(jnp.arange(p_len, dtype=jnp.int32), (b, p_len))
            hidden, cache = M.cached_forward(cfg, p, cache, M.TokenBlock(e, pos, jnp.ones((b, p_len), bool),
                                                                       jnp.full((b,), p_len, jnp.int32)))
            return jnp.argmax(M.logits_from_hidden(cfg, p, hidden[:, -1]), -1).astype(jnp.int32), cache

        @functools.partial(jax.jit, donate_argnums=1)
        def step(p, cache, ids):
            e = M.embed_tokens(cfg, p, ids[:, None])
            block = M.TokenBlock(e, cache.length[:, None], jnp.ones((b, 1), bool), jnp.ones((b,), jnp.int32))
            hidden, cache = M.cached_forward(cfg, p, cache, block)
            return jnp.argmax(M.logits_from_hidden(cfg, p, hidden[:, 0]), -1).astype(jnp.int32), cache

        self.prefill_cache, self.step = prefill_cache, step

    def prefill_ms(self, embeds, reps):
        import jax.numpy as jnp

        e = jnp.asarray(embeds)
        compiled = self.prefill.lower(self.params, e).compile()
        return 1e3 * _timed(lambda: compiled(self.params, e).block_until_ready(), reps)

    def encode_ms(self, frame, reps):
        compiled = self.encode.lower(self.params, frame).compile()
        compiled(self.params, frame).block_until_ready()
        return 1e3 * _timed(lambda: compiled(self.params, frame).block_until_ready(), reps)

    def decode_ms(self):
        ids, cache = self.prefill_cache(self.params, self.cache0(), self.prompt)
        ids, cache = self.step(self.params, cache, ids)  # compile + warm-up
        ids.block_until_ready()
        t0 = time.perf_counter()
        for _ in range(self.decode_steps):
            ids, cache = self.step(self.params, cache, ids)
        ids.block_until_ready()
        return 1e3 * (time.perf_counter() - t0) / self.decode_steps


class _TorchCPU:
    def __init__(self, ref, prompt, decode_steps):
        self.ref, self.prompt, self.decode_steps = ref, prompt, decode_steps

    def prefill_ms(self, embeds, reps):
        import torch

        e = torch.from_numpy(embeds)
        with torch.no_grad():
            run = lambda: self.ref.llm(inputs_embeds=e, use_cache=False, logits_to_keep=1).logits
            if reps > 1:
                run()  # warm-up; long single runs are warmed up by the short ones before them
            return 1e3 * _timed(run, reps)

    def encode_ms(self, frame, reps):
        self.ref.encode_frames(frame)
        return 1e3 * _timed(lambda: self.ref.encode_frames(frame), reps)

    def decode_ms(self):
        import torch

        llm = self.ref.llm
        with torch.no_grad():
            # transformers 5 renamed past_key_values to cache (argument and output); 4.x has the old name.
            key = "cache" if "cache" in inspect.signature(llm.forward).parameters else "past_key_values"
            first = llm(inputs_embeds=torch.from_numpy(self.prompt), use_cache=True, logits_to_keep=1)
            cache, ids = getattr(first, key), first.logits[:, -1].argmax(-1, keepdim=True)

            def step(ids, cache):  # transformers' DynamicCache grows by one token per call
                o = llm(input_ids=ids, use_cache=True, **{key: cache})
                return o.logits[:, -1].argmax(-1, keepdim=True), getattr(o, key)

            ids, cache = step(ids, cache)  # warm-up
            t0 = time.perf_counter()
            for _ in range(self.decode_steps):
                ids, cache = step(ids, cache)
            return 1e3 * (time.perf_counter() - t0) / self.decode_steps


def bench_cpu(args) -> dict:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch

    from streamvln_jax.convert.mapping import params_from_state_dict
    from streamvln_jax.convert.reference import Reference, rel_err
    from streamvln_jax.convert.tiny_writer import MID
    from streamvln_jax import model as M

    cfg = MID
    torch.set_num_threads(os.cpu_count() or 1)
    print(f"building the mid model (torch random init, {jax.device_count()} JAX CPU device(s), "
          f"{torch.get_num_threads()} torch threads)...", flush=True)
    ref = Reference(cfg, seed=0)
    params = jax.tree.map(jnp.asarray, params_from_state_dict(cfg, ref.state_dict()))
    print(f"  {M.count_params(params) / 1e6:.0f} M params, float32", flush=True)
    rng = np.random.default_rng(0)
    lengths = [int(x) for x in args.prefill.split(",")]
    embeds = {t: rng.normal(size=(1, t, cfg.llm.hidden_size)).astype(np.float32) for t in lengths}
    reps = {t: 3 if t <= 512 else 1 for t in lengths}  # the long prefill: one timed run (the CPU is shared)
    frame = rng.uniform(-1, 1, (1, cfg.vision.image_size, cfg.vision.image_size, 3)).astype(np.float32)
    prompt = embeds[lengths[0]]

    # Same weights: check the outputs agree before timing them.
    check = embeds[lengths[0]]
    ours_logits = jax.jit(lambda p, e: M.lm_logits(cfg, p, e))(params, check)
    err = rel_err(ours_logits, ref.logits(check))
    print(f"  logits rel. error ours vs transformers on {check.shape[1]} tokens: {err:.2e}", flush=True)

    ours, theirs = _OursCPU(cfg, params, prompt, args.decode_steps), _TorchCPU(ref, prompt, args.decode_steps)
    jobs = [(f"prefill_{t}_ms", lambda b, t=t: b.prefill_ms(embeds[t], reps[t])) for t in lengths]
    jobs += [("encode_frame_ms", lambda b: b.encode_ms(frame, 3)), ("decode_ms_per_token", lambda b: b.decode_ms())]
    print(f"\n{'CPU, mid model, float32, batch 1':<34}{'ours (JAX)':>12}{'transformers':>14}{'ours/theirs':>13}")
    rows = []
    for name, job in jobs:  # ours and theirs back to back, so both see the same machine load
        a, b = job(ours), job(theirs)
        rows.append((name, a, b))
        print(f"{name:<34}{a:>12.1f}{b:>14.1f}{a / b:>13.2f}", flush=True)
    print(f"(ms; decode: prompt {prompt.shape[1]} tokens, then {args.decode_steps} timed greedy steps; "
          "ratio < 1: ours is faster)")
    attention = bench_attention(args)
    ours, theirs = {k: a for k, a, _ in rows}, {k: b for k, _, b in rows}
    return {"mode": "cpu", "attention": attention, "config": "mid (Qwen2-0.5B dims, SigLIP 384/6 layers)", "dtype": "float32",
            "batch": 1, "logits_rel_err": err, "ours": ours, "transformers": theirs,
            "ratio_ours_over_transformers": {k: a / b for k, a, b in rows}}


# ------------------------------------------------------------------------------------------------------
# CPU: one-shot vs blocked attention


def _attention_inputs(t: int, s: int, heads: int, kv_heads: int, head_dim: int, filled: int, seed: int = 0):
    """Random float32 q/k/v and a cache mask: slots 0..filled-1 hold positions 0..filled-1, the T queries are
    the last T of them (causal); slots from `filled` on are empty."""
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.normal(size=(1, t, heads, head_dim)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(1, s, kv_heads, head_dim)), jnp.float32) for _ in range(2))
    slots, qpos = np.arange(s), filled - t + np.arange(t)
    mask = (slots < filled)[None, None, :] & (slots[None, None, :] <= qpos[None, :, None])
    return q, k, v, jnp.asarray(mask)


def _compiled_ms_and_temp(fn, inputs, reps: int) -> tuple[float, int]:
    import jax

    compiled = jax.jit(fn).lower(*inputs).compile()
    temp = compiled.memory_analysis().temp_size_in_bytes
    jax.block_until_ready(compiled(*inputs))
    return 1e3 * _timed(lambda: jax.block_until_ready(compiled(*inputs)), reps), int(temp)


def bench_attention(args) -> dict:
    """One-shot vs blocked attention rows: time (ms) and temp bytes, ratio blocked / one-shot."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp

    from streamvln_jax.convert.tiny_writer import MID
    from streamvln_jax.model import layers as L

    c = MID.llm
    t, s = args.attn_queries, args.attn_slots
    cases = [("window start, fwd", t, "fwd"), ("window start, full cache, fwd", s, "fwd"),
             ("window start, fwd+grad", t, "grad")]

    def grad_of(fn):
        def loss(q, k, v, mask):
            return jnp.sum(fn(q, k, v, mask) * q)
        return jax.grad(loss, argnums=(0, 1, 2))

    print(f"\nattention, {c.num_heads} heads / {c.num_kv_heads} KV x {c.head_dim}, float32, batch 1, T={t}, S={s}, "
          f"blocked tiles {L.Q_BLOCK}x{L.KV_BLOCK} ({jax.devices()[0].platform})")
    print(f"{'':<32}{'one-shot ms':>12}{'blocked ms':>12}{'ratio':>7}{'one-shot MB':>13}{'blocked MB':>12}{'ratio':>7}")
    rows = {}
    for name, filled, mode in cases:
        inputs = _attention_inputs(t, s, c.num_heads, c.num_kv_heads, c.head_dim, filled)
        fns = (L.one_shot_attention, L.blocked_attention)
        if mode == "grad":
            fns = tuple(grad_of(f) for f in fns)
        (ms_a, temp_a), (ms_b, temp_b) = (_compiled_ms_and_temp(f, inputs, args.attn_reps) for f in fns)
        rows[name] = {"filled_slots": filled, "one_shot_ms": ms_a, "blocked_ms": ms_b, "one_shot_temp_bytes": temp_a,
                      "blocked_temp_bytes": temp_b, "time_ratio": ms_b / ms_a, "temp_ratio": temp_b / temp_a}
        print(f"{name:<32}{ms_a:>12.1f}{ms_b:>12.1f}{ms_b / ms_a:>7.2f}{temp_a / 1e6:>13.1f}{temp_b / 1e6:>12.1f}"
              f"{temp_b / temp_a:>7.3f}", flush=True)
    print("(ratio = blocked / one-shot; MB = XLA temp bytes of the compiled call; window start: the cache holds "
          f"the T prefilled tokens, the other {s - t} slots empty; full cache: all {s} slots valid)")
    return {"shape": {"T": t, "S": s, "heads": c.num_heads, "kv_heads": c.num_kv_heads, "head_dim": c.head_dim},
            "tiles": [L.Q_BLOCK, L.KV_BLOCK], "rows": rows}


# ------------------------------------------------------------------------------------------------------
# GPU: 7B shapes


def device_random_params(cfg, seed: int = 0):
    """Random bf16 params made on the default device one leaf at a time (no f32 temporaries, no host copy)."""
    import jax
    import jax.numpy as jnp

    from streamvln_jax.model.params import ParamSpec, map_specs, param_specs

    dtype = jnp.dtype(cfg.param_dtype)
    counter = [0]

    def make(spec: ParamSpec):
        counter[0] += 1
        if spec.init in ("zeros", "ones"):
            fill = 0.0 if spec.init == "zeros" else 1.0
            return jax.jit(lambda: jnp.full(spec.shape, fill, dtype))()
        key = jax.random.key(seed * 1000 + counter[0])
        return jax.jit(lambda k: 0.02 * jax.random.normal(k, spec.shape, dtype))(key)

    return map_specs(make, param_specs(cfg))


def _decode_bytes(cfg, params, batch: int, capacity: int) -> int:
    """HBM bytes one decode step reads: every LLM weight but the embedding table (B rows of it), plus the
    whole K/V buffers (our attention reads all `capacity` slots of every layer)."""
    import numpy as np

    llm = params["llm"]
    weights = sum(x.nbytes for x in [*jax_leaves(llm["layers"]), llm["final_norm"], llm["lm_head"]])
    weights += batch * llm["embed"].shape[1] * llm["embed"].dtype.itemsize
    c = cfg.llm
    kv = 2 * c.num_layers * batch * capacity * c.num_kv_heads * c.head_dim * np.dtype("bfloat16").itemsize
    return int(weights + kv)


def jax_leaves(tree):
    import jax

    return jax.tree.leaves(tree)


def synthetic_cache(cfg, batch: int, capacity: int, filled: int, seed: int = 1):
    """A cache holding `filled` random tokens per row (positions 0..filled-1), made on device."""
    import jax
    import jax.numpy as jnp

    from streamvln_jax.model import KVCache

    c = cfg.llm
    shape = (c.num_layers, batch, capacity, c.num_kv_heads, c.head_dim)

    @jax.jit
    def make(key):
        kk, kv = jax.random.split(key)
        slots = jnp.arange(capacity, dtype=jnp.int32)
        return KVCache(k=jax.random.normal(kk, shape, jnp.bfloat16), v=jax.random.normal(kv, shape, jnp.bfloat16),
                       pos=jnp.broadcast_to(slots, (batch, capacity)),
                       valid=jnp.broadcast_to(slots < filled, (batch, capacity)),
                       length=jnp.full((batch,), filled, jnp.int32), overflow=jnp.zeros((batch,), bool))

    return make(jax.random.key(seed))


def bench_gpu_7b(args) -> dict:
    import jax
    import jax.numpy as jnp

    from streamvln_jax import model as M
    from streamvln_jax.config import load_config

    cfg = load_config(args.model_config).model  # streamvln_7b.yaml: bf16 weights and activations
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}); peak HBM bandwidth {args.peak_bw:.3g} B/s", flush=True)
    t0 = time.perf_counter()
    params = device_random_params(cfg)
    jax.block_until_ready(params)
    weight_bytes = sum(x.nbytes for x in jax.tree.leaves(params))
    print(f"random 7B params on device: {M.count_params(params) / 1e9:.2f} B params, {weight_bytes / 1e9:.1f} GB, "
          f"{time.perf_counter() - t0:.0f} s", flush=True)
    batches = [int(x) for x in args.batches.split(",")]
    lengths = [int(x) for x in args.prefill.split(",")]

    @jax.jit
    def prefill(p, e):
        return M.logits_from_hidden(cfg, p, M.decoder_hidden(cfg, p, e)[:, -1])

    @functools.partial(jax.jit, donate_argnums=1)
    def step(p, cache, ids):
        b = ids.shape[0]
        e = M.embed_tokens(cfg, p, ids[:, None])
        hidden, cache = M.cached_forward(cfg, p, cache, M.TokenBlock(e, cache.length[:, None], jnp.ones((b, 1), bool),
                                                                   jnp.ones((b,), jnp.int32)))
        return jnp.argmax(M.logits_from_hidden(cfg, p, hidden[:, 0]), -1).astype(jnp.int32), cache

    rows, results = [], {"prefill": {}, "decode": {}}
    for b in batches:
        for t in lengths:
            name = f"prefill B={b} T={t}"
            try:
                e = jax.random.normal(jax.random.key(b * 7 + t), (b, t, cfg.llm.hidden_size), jnp.bfloat16)
                prefill(params, e).block_until_ready()
                ms = 1e3 * _timed(lambda: prefill(params, e).block_until_ready(), args.reps)
                tok_s = b * t / (ms / 1e3)
                results["prefill"][f"B{b}_T{t}"] = {"ms": ms, "tokens_per_s": tok_s}
                rows.append((name, f"{ms:.1f} ms", f"{tok_s:,.0f} tok/s", ""))
            except Exception as err:  # e.g. RESOURCE_EXHAUSTED at batch 32 x 1900 tokens
                results["prefill"][f"B{b}_T{t}"] = {"error": str(err).splitlines()[0][:200]}
                rows.append((name, "failed", str(err).splitlines()[0][:60], ""))
            print(f"  {rows[-1][0]}: {rows[-1][1]}", flush=True)
        name = f"decode B={b} ctx={args.context}/{args.capacity}"
        try:
            cache = synthetic_cache(cfg, b, args.capacity, args.context)
            ids = jnp.zeros((b,), jnp.int32)
            for _ in range(2):  # compile + warm-up
                ids, cache = step(params, cache, ids)
            ids.block_until_ready()
            t0 = time.perf_counter()
            for _ in range(args.decode_steps):
                ids, cache = step(params, cache, ids)
            ids.block_until_ready()
            ms = 1e3 * (time.perf_counter() - t0) / args.decode_steps
            read = _decode_bytes(cfg, params, b, args.capacity)
            util = read / (ms / 1e3) / args.peak_bw
            results["decode"][f"B{b}"] = {"ms_per_step": ms, "tokens_per_s": b / (ms / 1e3), "bytes_per_step": read,
                                          "hbm_utilisation": util}
            rows.append((name, f"{ms:.2f} ms/step", f"{b / (ms / 1e3):,.0f} tok/s", f"HBM {100 * util:.0f}%"))
            del cache
        except Exception as err:
            results["decode"][f"B{b}"] = {"error": str(err).splitlines()[0][:200]}
            rows.append((name, "failed", str(err).splitlines()[0][:60], ""))
        print(f"  {rows[-1][0]}: {rows[-1][1]} {rows[-1][3]}", flush=True)

    title = f"{Path(args.model_config).stem}, {cfg.param_dtype}, {dev.device_kind}"
    print(f"\n{title:<34}{'time':>16}{'throughput':>18}{'bandwidth':>12}")
    for r in rows:
        print(f"{r[0]:<34}{r[1]:>16}{r[2]:>18}{r[3]:>12}")
    print(f"(HBM = (weights + whole KV buffers) read per decode step / step time / {args.peak_bw:.3g} B/s)")
    return {"mode": "gpu-7b", "device": dev.device_kind, "peak_bw": args.peak_bw, "weight_bytes": weight_bytes,
            "context": args.context, "capacity": args.capacity, **results}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gpu-7b", action="store_true", help="7B shapes, bf16, on the default JAX device")
    parser.add_argument("--prefill", default="200,1900", help="prefill lengths (comma-separated)")
    parser.add_argument("--decode-steps", type=int, default=None, help="timed decode steps (CPU 8, GPU 64)")
    parser.add_argument("--model-config", default=str(ROOT / "configs" / "streamvln_7b.yaml"),
                        help="--gpu-7b: model shapes (configs/tiny.yaml for a quick smoke run)")
    parser.add_argument("--batches", default="1,32", help="--gpu-7b batch sizes")
    parser.add_argument("--context", type=int, default=1900, help="--gpu-7b: tokens already in the cache")
    parser.add_argument("--capacity", type=int, default=2048, help="--gpu-7b: cache capacity (slots)")
    parser.add_argument("--reps", type=int, default=3, help="--gpu-7b: timed prefill repetitions")
    parser.add_argument("--peak-bw", type=float, default=3.35e12, help="peak HBM bandwidth, B/s (H100 SXM)")
    parser.add_argument("--attention-only", action="store_true", help="CPU: only the one-shot vs blocked table")
    parser.add_argument("--attn-queries", type=int, default=1864, help="attention rows: queries T (window start)")
    parser.add_argument("--attn-slots", type=int, default=4096, help="attention rows: cache slots S")
    parser.add_argument("--attn-reps", type=int, default=3, help="attention rows: timed repetitions (median)")
    parser.add_argument("--json", default=None, help="output JSON (default runs/bench/bench_model_<mode>.json)")
    args = parser.parse_args(argv)
    if args.decode_steps is None:
        args.decode_steps = 64 if args.gpu_7b else 8
    sys.path.insert(0, str(ROOT))
    mode = "gpu_7b" if args.gpu_7b else "attention_cpu" if args.attention_only else "cpu"
    run = {"gpu_7b": bench_gpu_7b, "attention_cpu": bench_attention, "cpu": bench_cpu}[mode]
    result = run(args)
    out = Path(args.json or ROOT / "runs" / "bench" / f"bench_model_{mode}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
