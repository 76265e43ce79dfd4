"""Where a batch-1 later turn's time goes: each piece of our jitted turn timed alone at the turn's own shapes,
next to the official approach's (torch) same piece, interleaved in one run, plus bare kernels in XLA vs torch.

    python tools/profile_agent.py --layers 2 --image-size 168 [--reps 15] [--json runs/bench/profile_agent.json]
    python tools/profile_agent.py --layers 2 --image-size 168 --flags     # + XLA CPU flag sweep (subprocesses)

The model, weights, tokenizer and token stream are tools/bench_agent.py's (`mid_config`, `shared_weights`). Both
sides are brought to the same later turn (`--turn`, default 5: the 6th turn of the first window) by running the
turns before it; then every piece is timed `--reps` times, ours and torch's alternately (the machine is shared:
alternating keeps load drifts out of the ratios), from copies of the same state (our state is donated; torch's
DynamicCache is cropped back after each call). Reported: p50 ms per piece, and ours / torch.

Pieces (ours, each its own jitted executable): the vision tower + projector + pool on one uint8 frame; the
later-turn prefill (`agent.turn.later_turn`, the fixed `turn_chunk` tokens, the last layer for the kept token
only) and `cached_forward` with every token through every layer (as torch), at `turn_chunk` and at exactly the
turn's real token count (the padding's cost); the decode (`decode_actions`: 3 cached one-token forwards + 4 action
heads); the whole device step (`agent_step` jitted, inputs already on the device); `StreamingAgent.act` (host
checks, transfer, dispatch, the state pytree, the actions back to the host). torch: the same vision, the tail
prefill at its exact length with the growing cache, 3 one-token steps, and the whole turn.
Kernels at the same shapes: the LLM's MLP matmul [T, 896] x [896, 4864] and attention of the turn's T queries
(14 heads, 2 kv heads, head_dim 64) over the cache's valid length and over all cache_capacity slots, with
layers.attention and as 5-D einsums. --candidates: attention formulations and the MLP with gate/up fused or not, vs torch.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

# XLA CPU flags that exist in jaxlib 0.10.2 (XLA aborts at start-up on an unknown flag; each set runs in its own
# process). Values other than the default only.
FLAG_SETS = {
    "default": "",
    "no_thunk_runtime": "--xla_cpu_use_thunk_runtime=false",
    "no_multi_thread_eigen": "--xla_cpu_multi_thread_eigen=false",
    "fast_math": "--xla_cpu_enable_fast_math=true",
    "no_xnnpack": "--xla_cpu_use_xnnpack=false",
    "onednn": "--xla_cpu_use_onednn=true",
    "prefer_vector_width_512": "--xla_cpu_prefer_vector_width=512",
    "no_ynn_fusion": "--xla_cpu_experimental_ynn_fusion_type=",  # no YNNPACK fusions: dots go to Eigen
}


def timed(fn, sync) -> float:
    began = time.perf_counter()
    sync(fn())
    return 1e3 * (time.perf_counter() - began)


def p50(xs) -> float:
    return float(np.percentile(xs, 50))


# ---------------------------------------------------------------------------------------------- HLO census

HLO_OPS = ("copy", "convert", "transpose", "scatter", "pad", "dynamic-update-slice", "dynamic-slice", "gather",
           "conditional", "while", "dot", "fusion", "custom-call", "concatenate", "broadcast")


def hlo_census(compiled_text: str) -> dict:
    """Counts of the ops of interest in an optimized HLO module, and the bytes the top-level copies move."""
    counts = Counter()
    copy_bytes = 0
    sizes = {"f32": 4, "s32": 4, "u32": 4, "pred": 1, "bf16": 2, "f16": 2, "u8": 1, "s8": 1}
    for line in compiled_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?[\w.\-]+ = (.+?) ([a-z][\w\-]*)\(", line)
        if not m:
            continue
        shape, op = m.groups()
        if op in HLO_OPS:
            counts[op] += 1
            arr = re.fullmatch(r"(\w+)\[([\d,]*)\]\S*", shape)
            if op == "copy" and arr:
                dtype, dims = arr.groups()
                n = int(np.prod([int(d) for d in dims.split(",") if d])) if dims else 1
                copy_bytes += n * sizes.get(dtype, 4)
    return {**{op: counts[op] for op in HLO_OPS}, "copy_bytes": copy_bytes}


# ---------------------------------------------------------------------------------------------- setup

def build(args):
    import jax

    import bench_agent as B
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    cfg = B.mid_config(args.layers, args.image_size)
    tokenizer = build_tiny_tokenizer([B.INSTRUCTION], vocab_size=cfg.model.llm.vocab_size)
    ref, params = B.shared_weights(cfg, tokenizer)
    frames = B.make_frames(cfg.model.vision.image_size, args.turn + 1)
    agent = StreamingAgent(cfg, params, tokenizer, batch_size=1)
    state = agent.reset([B.INSTRUCTION])
    phrases = []
    for t in range(args.turn):
        turn = agent.turn(state, frames[t][None])
        state = turn.state
        phrases.append(int(turn.phrase[0]))
    jax.block_until_ready(state)
    return B, cfg, tokenizer, ref, params, frames, agent, state, phrases


def copy_state(state):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(jnp.copy, state)


# ---------------------------------------------------------------------------------------------- ours

def our_pieces(cfg, agent, state, frame_u8):
    """name -> zero-arg callable returning something to block on, at the later turn's shapes."""
    import jax
    import jax.numpy as jnp

    from streamvln_jax.agent import turn as T
    from streamvln_jax.agent.step import agent_step
    from streamvln_jax.agent.state import draw_phrase
    from streamvln_jax.model.llava import encode_frames
    from streamvln_jax.model.qwen2 import TokenBlock, cached_forward

    st = agent.static
    params = agent.params  # as the agent runs them (per-layer trees on CPU)
    pixels = jnp.asarray(frame_u8[None])
    rows = jnp.ones((1,), bool)
    encode = jax.jit(lambda p, x: encode_frames(st.model, p, x))
    frame = encode(params, pixels)
    vox = jnp.full((1, st.tpf), -1, jnp.int32)
    phrase = draw_phrase(state.seed, state.turn)
    # the real token count of this turn's chunk: tail + this phrase's turn prompt + the frame's extra slots
    exact = int(st.layout.tail + state.turn_len[int(phrase[0])] + st.tpf - 1)
    later = jax.jit(lambda p, s, f: T.later_turn(st, p, s, rows, phrase, f, vox), donate_argnums=1)
    d = st.model.llm.hidden_size
    emb = jax.random.normal(jax.random.key(1), (1, exact, d), jnp.float32)

    def fwd(p, cache, pos, n):
        positions = pos[:, None] + jnp.arange(n, dtype=jnp.int32)[None]
        return cached_forward(st.model, p, cache, TokenBlock(emb[:, :n], positions, jnp.ones((1, n), bool),
                                                             jnp.full((1,), n, jnp.int32)))

    exact_fwd = jax.jit(lambda p, c, pos: fwd(p, c, pos, exact), donate_argnums=1)
    chunk_fwd = jax.jit(lambda p, c, pos: fwd_padded(p, c, pos), donate_argnums=1)

    def fwd_padded(p, cache, pos):
        n = st.turn_chunk
        e = jnp.pad(emb, ((0, 0), (0, n - exact), (0, 0)))
        positions = pos[:, None] + jnp.arange(n, dtype=jnp.int32)[None]
        return cached_forward(st.model, p, cache, TokenBlock(e, positions, jnp.arange(n)[None] < exact,
                                                             jnp.full((1,), exact, jnp.int32)))

    hidden = jnp.zeros((1, d), jnp.float32)
    decode = jax.jit(lambda p, c, pos, h: T.decode_actions(st, p, c, pos, h, rows), donate_argnums=1)
    step = jax.jit(agent_step, static_argnums=0, donate_argnums=2)

    def act():
        return agent.act(copy_state(state), frame_u8[None])[1]

    cache = state.cache
    return {
        "vision tower + projector + pool, 1 frame": lambda: encode(params, pixels),
        f"later-turn prefill (turn_chunk {st.turn_chunk} tokens)": lambda: later(params, copy_state(state), frame),
        f"cached_forward, {st.turn_chunk}-token chunk ({exact} real)": lambda: chunk_fwd(
            params, copy_state(cache), state.next_pos),
        f"cached_forward, exactly {exact} tokens": lambda: exact_fwd(params, copy_state(cache), state.next_pos),
        "decode: 3 cached 1-token steps + 4 action heads": lambda: decode(params, copy_state(cache), state.next_pos,
                                                                          hidden),
        "agent_step on the device (inputs already there)": lambda: step(st, params, copy_state(state), pixels,
                                                                        rows).actions,
        "StreamingAgent.act (host + device)": act,
    }, exact, {"step": step, "pixels": pixels, "rows": rows}


# ---------------------------------------------------------------------------------------------- torch

class TorchTurn:
    """The official approach (bench_agent.OfficialTorch) brought to a later turn, then its pieces one by one."""

    def __init__(self, B, ref, cfg, tokenizer, frames, phrases, turn):
        import torch
        from transformers import DynamicCache

        self.torch, self.ref = torch, ref
        self.off = B.OfficialTorch(ref, cfg, tokenizer)
        self.a = cfg.agent
        cache, cum, generated = DynamicCache(), None, []
        with torch.no_grad():
            for t in range(turn):  # same chunks as OfficialTorch.run (one window, no memory)
                frame = self.off.encode(frames[t:t + 1])
                ids = self.off.dlg.chunk(0, t, phrases[t])
                new = self.off.chunk_embeds(ids, None, frame) if t == 0 else torch.cat(
                    [ref.llm.model.embed_tokens(torch.tensor([generated])), self.off.chunk_embeds(ids, None, frame)],
                    dim=1)
                cum = new if cum is None else torch.cat([cum, new], dim=1)
                out = ref.llm(inputs_embeds=cum[:, cache.get_seq_length():], cache=cache, use_cache=True,
                              logits_to_keep=1)
                generated = [self.off.pick(out.logits)]
                for _ in range(self.a.actions_per_turn - 1):
                    out = ref.llm(input_ids=torch.tensor([[generated[-1]]]), cache=cache, use_cache=True,
                                  logits_to_keep=1)
                    generated.append(self.off.pick(out.logits))
        self.cache, self.cum, self.generated = cache, cum, generated
        self.base = cache.get_seq_length()
        self.frame_u8 = frames[turn:turn + 1]
        self.ids = self.off.dlg.chunk(0, turn, 0)

    def crop(self):
        """Back to the turn's start (transformers 5 crops by a negative count of tokens to remove)."""
        extra = self.cache.get_seq_length() - self.base
        if extra:
            self.cache.crop(-extra)

    def tail(self):
        torch = self.torch
        frame = self.off.encode(self.frame_u8)
        new = torch.cat([self.ref.llm.model.embed_tokens(torch.tensor([self.generated])),
                         self.off.chunk_embeds(self.ids, None, frame)], dim=1)
        return torch.cat([self.cum, new], dim=1)[:, self.base:]

    def pieces(self):
        torch = self.torch
        tail = self.tail()
        self.tail_len = tail.shape[1]
        ref, cache = self.ref, self.cache

        def vision():
            with torch.no_grad():
                return self.off.encode(self.frame_u8)

        def prefill():
            with torch.no_grad():
                out = ref.llm(inputs_embeds=tail, cache=cache, use_cache=True, logits_to_keep=1)
            self.crop()
            return out.logits

        def decode():
            with torch.no_grad():
                ref.llm(inputs_embeds=tail, cache=cache, use_cache=True, logits_to_keep=1)
                began = time.perf_counter()
                tok = self.off.action_ids[1]
                for _ in range(self.a.actions_per_turn - 1):
                    out = ref.llm(input_ids=torch.tensor([[int(tok)]]), cache=cache, use_cache=True,
                                  logits_to_keep=1)
                    tok = self.off.pick(out.logits)
                ms = 1e3 * (time.perf_counter() - began)
            self.crop()
            return ms

        def whole():
            with torch.no_grad():
                t = self.tail()
                out = ref.llm(inputs_embeds=t, cache=cache, use_cache=True, logits_to_keep=1)
                gen = [self.off.pick(out.logits)]
                for _ in range(self.a.actions_per_turn - 1):
                    out = ref.llm(input_ids=torch.tensor([[gen[-1]]]), cache=cache, use_cache=True,
                                  logits_to_keep=1)
                    gen.append(self.off.pick(out.logits))
            self.crop()
            return gen

        return {"vision": vision, "prefill": prefill, "decode": decode, "whole": whole}


# ---------------------------------------------------------------------------------------------- kernels

def kernel_pieces(t: int, length: int, capacity: int):
    """(name, ours, torch) for bare kernels at the turn's shapes, float32."""
    import jax
    import jax.numpy as jnp
    import torch
    import torch.nn.functional as F

    import bench_agent as B
    from streamvln_jax.model.layers import attention

    rng = np.random.default_rng(0)
    x = rng.standard_normal((t, 896), np.float32)
    w = rng.standard_normal((896, 4864), np.float32) * 0.03
    xj, wj, xt, wt = jnp.asarray(x), jnp.asarray(w), torch.from_numpy(x), torch.from_numpy(w)
    mm = jax.jit(lambda a, b: a @ b)
    x1j, x1t = xj[:1], xt[:1]
    out = [(f"matmul [{t}, 896] x [896, 4864]", lambda: mm(xj, wj), lambda: xt @ wt),
           ("matmul [1, 896] x [896, 4864]", lambda: mm(x1j, wj), lambda: x1t @ wt)]
    # The per-layer weight copy: 2 layers of x @ W_i (W_i [896, 4864]) scanned over a stacked [2, 896, 4864] vs
    # an unrolled loop over 2 separate weights (unstack_layers); torch: the loop over separate weights.
    stack = jnp.stack([wj, wj * 0.5])
    layers = (wj, wj * 0.5)

    def scanned(x, ws):
        return jax.lax.scan(lambda c, w: (jnp.tanh(c @ w)[:, :896], None), x, ws)[0]

    def unrolled(x, ws):
        for w in ws:
            x = jnp.tanh(x @ w)[:, :896]
        return x

    scan_j, loop_j = jax.jit(scanned), jax.jit(unrolled)
    layers_t = (wt, wt * 0.5)

    def loop_t():
        x = x1t
        for w in layers_t:
            x = torch.tanh(x @ w)[:, :896]
        return x

    out += [("2 layers x @ W, W scanned out of a [2, 896, 4864] stack", lambda: scan_j(x1j, stack), loop_t),
            ("2 layers x @ W, separate weights (unrolled)", lambda: loop_j(x1j, layers), loop_t)]
    for s in (length, capacity):
        q = rng.standard_normal((1, t, 14, 64), np.float32)
        k = rng.standard_normal((1, s, 2, 64), np.float32)
        v = rng.standard_normal((1, s, 2, 64), np.float32)
        mask = np.ones((1, t, s), bool)
        qj, kj, vj, mj = map(jnp.asarray, (q, k, v, mask))
        entry = jax.jit(attention)
        one = jax.jit(B.einsum_5d_attention)
        qt = torch.from_numpy(q).transpose(1, 2)
        kt = torch.from_numpy(k).transpose(1, 2)
        vt = torch.from_numpy(v).transpose(1, 2)
        mt = torch.from_numpy(mask)[:, None]

        def sdpa(qt=qt, kt=kt, vt=vt, mt=mt):
            return F.scaled_dot_product_attention(qt, kt, vt, attn_mask=mt, enable_gqa=True)

        out.append((f"attention {t} q over {s} slots (layers.attention)",
                    lambda e=entry, a=(qj, kj, vj, mj): e(*a), sdpa))
        out.append((f"attention {t} q over {s} slots (5-D einsums)", lambda e=one, a=(qj, kj, vj, mj): e(*a),
                    sdpa))
    return out


# ---------------------------------------------------------------------------------------------- candidates

NEG_INF = -1e30


def attention_candidates():
    """name -> fn(q, k, v, mask): formulations of the same masked GQA attention (q [B,T,H,D], k/v [B,S,KV,D],
    mask [B,T,S]); "layers.attention" is the library's (the one-shot path at these sizes)."""
    import jax
    import jax.numpy as jnp

    import bench_agent as B
    from streamvln_jax.model.layers import attention

    f32 = jnp.float32

    def additive_bias(q, k, v, mask):  # the same with the mask as a float bias
        b, t, h, d = q.shape
        qg = q.reshape(b, t, k.shape[2], h // k.shape[2], d)
        bias = jnp.where(mask, 0.0, NEG_INF)[:, None, None]
        s = jnp.einsum("btkgd,bskd->bkgts", qg, k, preferred_element_type=f32) * d**-0.5 + bias
        return jnp.einsum("bkgts,bskd->btkgd", jax.nn.softmax(s, axis=-1), v).reshape(b, t, h, d)

    def grouped_rows(q, k, v, mask, normalise_after=False):  # [B, KV, G*T, D] queries: two batched matmuls
        b, t, h, d = q.shape
        kv = k.shape[2]
        qg = q.reshape(b, t, kv, h // kv, d).transpose(0, 2, 3, 1, 4).reshape(b, kv, -1, d)
        s = jnp.einsum("bkqd,bskd->bkqs", qg, k, preferred_element_type=f32) * d**-0.5
        m = jnp.broadcast_to(mask[:, None, None], (b, kv, h // kv, t, k.shape[1])).reshape(s.shape)
        s = jnp.where(m, s, NEG_INF)
        if normalise_after:
            e = jnp.exp(s - s.max(-1, keepdims=True))
            o = jnp.einsum("bkqs,bskd->bkqd", e, v) / e.sum(-1, keepdims=True)
        else:
            o = jnp.einsum("bkqs,bskd->bkqd", jax.nn.softmax(s, axis=-1), v)
        return o.reshape(b, kv, h // kv, t, d).transpose(0, 3, 1, 2, 4).reshape(b, t, h, d)

    def per_kv_head(q, k, v, mask):  # a Python loop over KV heads of 2-D-per-row matmuls
        b, t, h, d = q.shape
        kv = k.shape[2]
        g = h // kv
        outs = []
        for j in range(kv):
            qj = q[:, :, j * g:(j + 1) * g].reshape(b, t * g, d)
            s = jnp.einsum("bqd,bsd->bqs", qj, k[:, :, j], preferred_element_type=f32) * d**-0.5
            s = jnp.where(jnp.repeat(mask, g, axis=1), s, NEG_INF)
            outs.append(jnp.einsum("bqs,bsd->bqd", jax.nn.softmax(s, axis=-1), v[:, :, j]).reshape(b, t, g, d))
        return jnp.concatenate(outs, axis=2)

    return {
        "einsum [B,KV,G,T,S] (one-shot)": B.einsum_5d_attention,
        "einsum [B,KV,G,T,S], additive mask bias": additive_bias,
        "jax.nn.dot_product_attention (xla)": lambda q, k, v, m: jax.nn.dot_product_attention(
            q, k, v, mask=m[:, None], implementation="xla"),
        "loop over KV heads, [G*T, S] per head": per_kv_head,
        "[B,KV,G*T,S], softmax then values": grouped_rows,
        "[B,KV,G*T,S], values then divide": lambda q, k, v, m: grouped_rows(q, k, v, m, True),
        "layers.attention (now)": attention,
    }


def candidate_rows(t: int, lengths) -> list:
    """(name, xla fn, torch fn, max |diff| vs layers.attention) for attention candidates at [t q, s slots, 14 heads,
    2 kv heads, head_dim 64] per s, and the SwiGLU MLP at t and 1 rows with gate/up as two [896, 4864] weights vs
    one [896, 9728]; float32, with a causal cache-like mask (the last t slots causal, 10 empty slots at the end)."""
    import jax
    import jax.numpy as jnp
    import torch
    import torch.nn.functional as F

    rng = np.random.default_rng(0)
    rows = []
    for s in lengths:
        q = rng.standard_normal((1, t, 14, 64), np.float32)
        k, v = (rng.standard_normal((1, s, 2, 64), np.float32) for _ in range(2))
        filled = s - 10
        slots, qpos = np.arange(s), filled - t + np.arange(t)
        mask = ((slots < filled)[None, :] & (slots[None, :] <= qpos[:, None]))[None]
        args = tuple(map(jnp.asarray, (q, k, v, mask)))
        qt, kt, vt = (torch.from_numpy(x).transpose(1, 2) for x in (q, k, v))
        mt = torch.from_numpy(mask)[:, None]
        ref = None
        for name, fn in reversed(list(attention_candidates().items())):
            jf = jax.jit(fn)
            out = np.asarray(jf(*args))
            ref = out if ref is None else ref
            rows.append((f"attention {t} q over {s} slots: {name}", lambda f=jf, a=args: f(*a),
                         lambda qt=qt, kt=kt, vt=vt, mt=mt: F.scaled_dot_product_attention(
                             qt, kt, vt, attn_mask=mt, enable_gqa=True), float(np.abs(out - ref).max())))
    g, u = (rng.standard_normal((896, 4864), np.float32) * 0.03 for _ in range(2))
    dn = rng.standard_normal((4864, 896), np.float32) * 0.03
    gj, uj, dj = map(jnp.asarray, (g, u, dn))
    guj = jnp.concatenate([gj, uj], axis=1)
    gt, ut, dt = map(torch.from_numpy, (g, u, dn))
    separate = jax.jit(lambda x, g, u, d: (jax.nn.silu(x @ g) * (x @ u)) @ d)

    @jax.jit
    def fused(x, gu, d):
        h = x @ gu
        return (jax.nn.silu(h[:, :4864]) * h[:, 4864:]) @ d

    for n in (t, 1):
        x = rng.standard_normal((n, 896), np.float32)
        xj, xt = jnp.asarray(x), torch.from_numpy(x)
        ref = np.asarray(separate(xj, gj, uj, dj))

        def torch_mlp(xt=xt):
            return (F.silu(xt @ gt) * (xt @ ut)) @ dt

        rows.append((f"MLP {n} rows: gate, up [896, 4864] each", lambda x=xj: separate(x, gj, uj, dj), torch_mlp, 0.0))
        rows.append((f"MLP {n} rows: gate|up one [896, 9728]", lambda x=xj: fused(x, guj, dj), torch_mlp,
                     float(np.abs(np.asarray(fused(xj, guj, dj)) - ref).max())))
    return rows


def run_candidates(args) -> dict:
    """The candidates and torch interleaved, args.reps rounds, in one process."""
    import jax
    import torch

    torch.set_num_threads(len(os.sched_getaffinity(0)))
    rows = candidate_rows(args.candidate_tokens, args.candidate_slots)
    for _, fn, tfn, _ in rows:
        jax.block_until_ready(fn())
        tfn()
    times = {name: ([], []) for name, *_ in rows}
    for _ in range(args.reps):
        for name, fn, tfn, _ in rows:
            times[name][0].append(timed(fn, jax.block_until_ready))
            times[name][1].append(timed(tfn, lambda _: None))
    res = {"load_before": os.getloadavg(), "reps": args.reps, "candidates": {
        name: {"xla_ms": p50(times[name][0]), "xla_p10_ms": float(np.percentile(times[name][0], 10)),
               "torch_ms": p50(times[name][1]), "ratio": p50(times[name][0]) / p50(times[name][1]),
               "max_abs_diff": diff} for name, _, _, diff in rows}}
    print(f"candidates, p50 of {args.reps}; load {res['load_before'][0]:.1f}")
    print(f"{'kernel':<78}{'xla ms':>8}{'p10':>7}{'torch':>8}{'ratio':>7}{'max|diff|':>11}")
    for name, r in res["candidates"].items():
        print(f"{name:<78}{r['xla_ms']:>8.2f}{r['xla_p10_ms']:>7.2f}{r['torch_ms']:>8.2f}{r['ratio']:>7.2f}"
              f"{r['max_abs_diff']:>11.1e}")
    return res


# ---------------------------------------------------------------------------------------------- main

def run_profile(args) -> dict:
    import jax
    import torch

    torch.set_num_threads(len(os.sched_getaffinity(0)))
    B, cfg, tokenizer, ref, params, frames, agent, state, phrases = build(args)
    st = agent.static
    length = int(state.cache.length[0])
    ours, exact, extra = our_pieces(cfg, agent, state, frames[args.turn])
    if args.ours_only:  # the flag sweep: XLA flags do not touch torch
        theirs = dict.fromkeys(("vision", "prefill", "decode", "whole"), lambda: 0.0)
        tail_len = None
    else:
        tt = TorchTurn(B, ref, cfg, tokenizer, frames, phrases, args.turn)
        theirs = tt.pieces()
        tail_len = tt.tail_len
    pairs = list(zip(ours.items(), [theirs["vision"], theirs["prefill"], theirs["prefill"], theirs["prefill"],
                                    theirs["decode"], theirs["whole"], theirs["whole"], theirs["whole"]]))
    kernels = kernel_pieces(st.turn_chunk, length, st.agent.cache_capacity)

    def sync_j(x):
        jax.block_until_ready(x)

    def run_torch(fn):
        began = time.perf_counter()
        r = fn()
        ms = 1e3 * (time.perf_counter() - began)
        return r if fn is theirs["decode"] else ms

    for (_, fn), tfn in pairs:  # compile + warm
        sync_j(fn())
        run_torch(tfn)
    for _, fn, tfn in kernels:
        sync_j(fn())
        tfn()
    rows = {name: ([], []) for (name, _), _ in pairs}
    krows = {name: ([], []) for name, _, _ in kernels}
    for _ in range(args.reps):
        for (name, fn), tfn in pairs:
            rows[name][0].append(timed(fn, sync_j))
            rows[name][1].append(run_torch(tfn))
        for name, fn, tfn in kernels:
            krows[name][0].append(timed(fn, sync_j))
            krows[name][1].append(1.0 if args.ours_only else timed(tfn, lambda _: None))
    step_hlo = extra["step"].lower(st, agent.params, state, extra["pixels"], extra["rows"]).compile().as_text()
    return {
        "layers": args.layers, "image_size": args.image_size, "turn": args.turn, "reps": args.reps,
        "cache_length": length, "cache_capacity": st.agent.cache_capacity, "turn_chunk": st.turn_chunk,
        "exact_tokens": exact, "torch_tail_tokens": tail_len, "load_before": os.getloadavg(),
        "pieces": {n: {"ours_ms": p50(a), "torch_ms": p50(b), "ratio": p50(a) / max(p50(b), 1e-9)}
                   for n, (a, b) in rows.items()},
        "kernels": {n: {"xla_ms": p50(a), "torch_ms": p50(b), "ratio": p50(a) / p50(b)} for n, (a, b) in krows.items()},
        "agent_step_hlo": hlo_census(step_hlo),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def print_profile(res: dict) -> None:
    print(f"{res['layers']} layers, {res['image_size']} px, later turn {res['turn']}: cache {res['cache_length']} of "
          f"{res['cache_capacity']} slots; our chunk {res['turn_chunk']} tokens ({res['exact_tokens']} real), torch's "
          f"tail {res['torch_tail_tokens']}; p50 of {res['reps']}; load {res['load_before'][0]:.1f}"
          + (f"; XLA_FLAGS={res['xla_flags']}" if res["xla_flags"] else ""))
    print(f"{'piece':<58}{'ours ms':>9}{'torch ms':>10}{'ratio':>7}")
    for name, r in res["pieces"].items():
        print(f"{name:<58}{r['ours_ms']:>9.1f}{r['torch_ms']:>10.1f}{r['ratio']:>7.2f}")
    for name, r in res["kernels"].items():
        print(f"{name:<58}{r['xla_ms']:>9.2f}{r['torch_ms']:>10.2f}{r['ratio']:>7.2f}")
    print("agent_step optimized HLO:", ", ".join(f"{k} {v}" for k, v in res["agent_step_hlo"].items()))


STEP = "agent_step on the device (inputs already there)"
VISION = "vision tower + projector + pool, 1 frame"
DECODE = "decode: 3 cached 1-token steps + 4 action heads"


def flag_sweep(args) -> dict:
    """Each flag set in its own process (XLA reads XLA_FLAGS once); the default set runs first and last."""
    chosen = args.flag_sets or [n for n in FLAG_SETS if n != "default"]
    names = ["default"] + [n for n in chosen if n != "default"] + ["default"]
    out = []
    for name in names:
        env = {**os.environ, "XLA_FLAGS": FLAG_SETS[name]}
        path = Path(f"/tmp/profile_agent_{name}_{len(out)}.json")
        cmd = [sys.executable, __file__, "--layers", str(args.layers), "--image-size", str(args.image_size),
               "--reps", str(args.flag_reps), "--turn", str(args.turn), "--json", str(path), "--ours-only"]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            out.append({"flags": name, "error": proc.stderr.strip().splitlines()[-1:]})
            print(f"{name}: failed: {out[-1]['error']}", flush=True)
            continue
        res = json.loads(path.read_text())
        out.append({"flags": name, "XLA_FLAGS": FLAG_SETS[name], "pieces": res["pieces"], "kernels": res["kernels"]})
        p, k = res["pieces"], res["kernels"]
        mm = next(v for n, v in k.items() if n.startswith("matmul [") and not n.startswith("matmul [1,"))
        print(f"{name:<24} agent_step {p[STEP]['ours_ms']:6.1f} ms; vision {p[VISION]['ours_ms']:5.1f}; decode "
              f"{p[DECODE]['ours_ms']:5.1f}; MLP matmul {mm['xla_ms']:5.2f}", flush=True)
    return {"flag_sweep": out}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--image-size", type=int, default=168)
    parser.add_argument("--turn", type=int, default=5, help="the later turn profiled (1..7: within the 1st window)")
    parser.add_argument("--reps", type=int, default=15)
    parser.add_argument("--flags", action="store_true", help="also sweep XLA CPU flags (one process per set)")
    parser.add_argument("--flag-reps", type=int, default=7)
    parser.add_argument("--flag-sets", nargs="+", choices=sorted(FLAG_SETS), default=None,
                        help="the sweep's sets (default: all), each between two default runs")
    parser.add_argument("--ours-only", action="store_true", help="skip torch (the flag sweep's runs)")
    parser.add_argument("--flags-only", action="store_true", help="only the XLA CPU flag sweep")
    parser.add_argument("--candidates", action="store_true",
                        help="only the attention / MLP formulation candidates vs torch (one process)")
    parser.add_argument("--candidate-tokens", type=int, default=54)
    parser.add_argument("--candidate-slots", type=int, nargs="+", default=[384, 512])
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if not 1 <= args.turn < 8:
        parser.error("--turn must be a later turn of the first window (1..7)")
    if args.candidates:
        res = run_candidates(args)
    elif args.flags_only:
        res = flag_sweep(args)
    else:
        res = run_profile(args)
        print_profile(res)
    if args.flags:
        res.update(flag_sweep(args))
    name = "profile_agent_candidates.json" if args.candidates else f"profile_agent_{args.layers}l.json"
    path = Path(args.json or ROOT / "runs" / "bench" / name)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
