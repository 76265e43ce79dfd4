"""Streaming agent latency: our jitted agent against the official approach (PyTorch/transformers, growing
past_key_values) and against no cache reuse (the whole window recomputed every turn), on one random model.

    python tools/bench_agent.py [--layers 24] [--image-size 224] [--json runs/bench/bench_agent.json]
    python tools/bench_agent.py --gpu-7b [--dry-run]       # 7B shapes, random bf16 weights made on the device

CPU mode. One random model for all three, shared weights: Qwen2-0.5B dims (hidden 896, 14 heads, 2 kv heads,
head_dim 64, intermediate 4864, `--layers` deep, 24 by default), vocab 1024 (the tiny tokenizer's), a small
SigLIP (hidden 384, 6 layers, 6 heads, 14 px patches, `--image-size` px), float32, batch 1. The LM head is edited
so greedy decoding never picks STOP (as streamvln_jax.testing.never_stop_head), so every window has 8 full turns.
  (a) ours: `StreamingAgent.act` (one jitted executable per turn, fixed-shape KV cache).
  (b) official: docs/streamvln_facts.md, "Streaming inference" in
  transformers: per turn SigLIP + projector + pool on the current frame
      (plus the 8 memory frames, re-encoded, at a window start); the chunk's embeddings (last turn's generated ids,
      <|im_end|>\\n, the user turn with the frame spliced) appended to the cumulative inputs_embeds; Qwen2ForCausalLM
      over the unprocessed tail with the growing DynamicCache; then 3 cached one-token steps: 4 actions, as HF
      generate does (the 5th call that would emit <|im_end|> is left out, which favours (b)). Reset every 8 turns.
  (c) no cache reuse: the same dialogue, rebuilt every turn; 4 full forwards per turn (the context, then the
      context plus each of the first 3 new actions: "one full forward per turn plus 3 more"), jitted
      `decoder_hidden` padded to multiples of --bucket tokens. Frame features are computed once per frame (the
      LLM context is what is recomputed).
Greedy choice among the 4 action ids in all three (our agent's constrained decoding), so the three run the same
token stream; the table reports how many actions (b) and (c) share with (a).
(a) and (b) run in lockstep, one turn of each in turn, so load drifts on a shared machine hit both alike;
the table gives p50 of all turns, of the window starts and of the later turns. torch gets as many threads as the
process has cores (`taskset -c 1 python tools/bench_agent.py ...` pins both sides to one core).
Warm-up (untimed): 2 turns (a window start and a later turn) of a throwaway episode for (a) and (b); for (c)
one forward per bucket length (--skip-no-cache skips (c)). Then 24 timed turns = 3 windows (the 2nd and 3rd start with memory). Turns/s at
batch 8: our agent over one 8-turn window after the same warm-up.

--gpu-7b: configs/streamvln_7b.yaml shapes, random bf16 weights from a jitted init on the device, tiny tokenizer
(ids < 1024 within the 152064 vocab); ms per turn (p50/p90, 3 windows) at batch 1 and turns/s at batch 32.
--dry-run builds everything abstractly (jax.eval_shape of the init and of one agent step) without running it.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

INSTRUCTION = ("walk out of the bedroom and turn left, go down the hallway past the kitchen and stop "
               "in front of the wooden door at the end.")
WINDOW_TURNS = 8
TIMED_TURNS = 24


# ---------------------------------------------------------------------------------------------- setup

def mid_config(layers: int, image_size: int):
    from streamvln_jax.config import load_config

    v = ["hidden_size=384", "intermediate_size=1536", "num_layers=6", "num_heads=6", "patch_size=14",
         f"image_size={image_size}"]
    llm = ["hidden_size=896", "intermediate_size=4864", f"num_layers={layers}", "num_heads=14", "num_kv_heads=2",
           "head_dim=64", "vocab_size=1024", "rope_theta=1000000.0", "rms_norm_eps=1e-6"]
    overrides = [f"model.vision.{x}" for x in v] + [f"model.llm.{x}" for x in llm]
    overrides += ["agent.frame_store_capacity=64", "agent.max_instruction_tokens=64",
                  "agent.prefill_buckets=4", "agent.slot_buckets=4"]  # the 7B defaults (tiny.yaml has 1 and 1)
    cfg = load_config(ROOT / "configs" / "tiny.yaml", overrides)
    return load_config(ROOT / "configs" / "tiny.yaml", overrides + [f"agent.cache_capacity={cache_slots(cfg)}"])


def cache_slots(cfg, tokenizer=None) -> int:
    """The smallest multiple of 256 slots that holds one window: our agent's attention spans the whole cache."""
    from streamvln_jax.agent.state import AgentStatic
    from streamvln_jax.agent.prompts import make_layout
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    tokenizer = tokenizer or build_tiny_tokenizer([INSTRUCTION], vocab_size=cfg.model.llm.vocab_size)
    layout = make_layout(tokenizer, cfg.agent.prompt_style, cfg.agent.max_instruction_tokens)
    return -(-AgentStatic(cfg.model, cfg.agent, layout, 1).window_tokens // 256) * 256


def shared_weights(cfg, tokenizer):
    """torch modules and the same weights as a JAX params tree; the LM head never prefers STOP."""
    import jax.numpy as jnp
    import torch

    from streamvln_jax.convert.mapping import params_from_state_dict
    from streamvln_jax.convert.reference import Reference
    from streamvln_jax.text.tokenizer import action_token_ids

    ref = Reference(cfg.model, seed=0)
    stop, fwd, left, _ = action_token_ids(tokenizer)
    with torch.no_grad():  # max(FORWARD, LEFT) >= 0 = STOP's logit (streamvln_jax.testing.never_stop_head)
        w = ref.llm.lm_head.weight
        w[stop] = 0.0
        w[left] = -w[fwd]
    for module in (ref.vision, ref.llm):  # the fastest attention transformers offers on CPU, for the baseline
        module.set_attn_implementation("sdpa")
    params = params_from_state_dict(cfg.model, ref.state_dict())
    import jax
    return ref, jax.tree.map(jnp.asarray, params)


def make_frames(size: int, turns: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (turns, size, size, 3), dtype=np.uint8)


def memory_turns(window_first: int, actions_per_turn: int, memory_frames: int) -> list[int]:
    # Steps 0, t0/8, ..., 7 t0/8 with t0 the window's first step
    # (docs/streamvln_facts.md, "Streaming inference"); one frame per turn.
    t0 = window_first * actions_per_turn
    return [s // actions_per_turn for s in range(0, t0, t0 // memory_frames)] if t0 else []


def percentiles(ms: list[float]) -> dict:
    return {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
            "mean_ms": float(np.mean(ms)), "turn_ms": [float(x) for x in ms]}


class Dialogue:
    """The official dialogue's ids per chunk
    (docs/streamvln_facts.md, "Dialogue template and labels", "Streaming inference"): a window start, or for a later
    turn the last reply's tail (<|im_end|>\\n) and the user turn. Placeholders stay in; visual tokens replace them."""

    def __init__(self, tokenizer, cfg):
        from streamvln_jax.text import dialogue
        from streamvln_jax.text.tokenizer import action_token_ids, special_ids

        self.tokenizer, self.cfg, self.d = tokenizer, cfg, dialogue
        self.ids = special_ids(tokenizer)
        self.action_ids = action_token_ids(tokenizer)

    def chunk(self, window_first: int, turn: int, phrase: int) -> list[int]:
        if turn == window_first:
            return self.d.encode_window_start(self.tokenizer, INSTRUCTION, window_first > 0, phrase)
        return [self.ids.im_end, self.ids.newline] + self.d.encode_turn_prompt(self.tokenizer, phrase)

    def is_memory(self, tid: int) -> bool:
        return tid == self.d.MEMORY_PLACEHOLDER

    def is_image(self, tid: int) -> bool:
        return tid == self.d.IMAGE_PLACEHOLDER


# ---------------------------------------------------------------------------------------------- (a) ours

def einsum_5d_attention(q, k, v, mask):
    """One-shot attention as two 5-D einsums over float32 scores [B, KV, G, T, S]: a formulation that
    tools/profile_agent.py times against layers.attention and torch's SDPA."""
    import jax
    import jax.numpy as jnp

    b, t, h, d = q.shape
    qg = q.reshape(b, t, k.shape[2], h // k.shape[2], d)
    s = jnp.einsum("btkgd,bskd->bkgts", qg, k, preferred_element_type=jnp.float32) * d**-0.5
    if mask is not None:
        s = jnp.where(mask[:, None, None], s, -1e30)
    p = jax.nn.softmax(s, axis=-1).astype(v.dtype)
    return jnp.einsum("bkgts,bskd->btkgd", p, v).reshape(b, t, h, d)


def our_turns(agent, frames, turns: int):
    """Yields (ms, actions of row 0, phrase of row 0) per turn of agent.act after a 2-turn warm-up episode."""
    batch = agent.batch_size
    state = agent.reset([INSTRUCTION] * batch)
    for t in range(2):  # warm-up: a window start and a later turn compile the one executable
        state, _ = agent.act(state, np.repeat(frames[t][None], batch, 0))
    state = agent.reset([INSTRUCTION] * batch)
    yield None  # warmed up
    for t in range(turns):
        rgb = np.repeat(frames[t][None], batch, 0)
        began = time.perf_counter()
        turn = agent.turn(state, rgb)  # returns host numpy actions: synchronised
        state = turn.state
        yield 1e3 * (time.perf_counter() - began), turn.actions[0].tolist(), int(turn.phrase[0])


def run_ours(cfg, params, tokenizer, frames, batch: int, turns: int) -> tuple[list[float], list, list]:
    """Per-turn wall ms of agent.act after a 2-turn warm-up episode; also the actions and phrases of row 0."""
    from streamvln_jax.agent import StreamingAgent

    gen = our_turns(StreamingAgent(cfg, params, tokenizer, batch_size=batch), frames, turns)
    next(gen)
    ms, actions, phrases = (list(x) for x in zip(*gen))
    return ms, actions, phrases


# ---------------------------------------------------------------------------------------------- (b) official

class OfficialTorch:
    """docs/streamvln_facts.md, "Streaming inference" in transformers, float32, torch.no_grad."""

    def __init__(self, ref, cfg, tokenizer):
        import torch

        self.torch, self.ref, self.cfg = torch, ref, cfg
        self.dlg = Dialogue(tokenizer, cfg)
        self.action_ids = torch.tensor(self.dlg.action_ids)

    def encode(self, pixels_u8: np.ndarray):
        torch = self.torch
        import torch.nn.functional as F

        x = torch.from_numpy(pixels_u8).permute(0, 3, 1, 2).float() / 255.0
        feats = self.ref.vision(pixel_values=(x - 0.5) / 0.5, output_hidden_states=True).hidden_states[-1]
        proj = self.ref.projector(feats)  # projector before pooling (docs/streamvln_facts.md, "Projector and pooling")
        n, p, c = proj.shape
        g = int(round(p ** 0.5))
        out = (g + 1) // 2
        pooled = F.interpolate(proj.view(n, g, g, c).permute(0, 3, 1, 2), size=[out, out], mode="bilinear")
        return pooled.permute(0, 2, 3, 1).reshape(n, out * out, c)

    def chunk_embeds(self, ids: list[int], memory, frame):
        torch = self.torch
        pieces, text = [], []

        def flush():
            if text:
                pieces.append(self.ref.llm.model.embed_tokens(torch.tensor([text])))
                text.clear()

        for tid in ids:
            if self.dlg.is_memory(tid) or self.dlg.is_image(tid):
                flush()
                pieces.append((memory.reshape(1, -1, memory.shape[-1]) if self.dlg.is_memory(tid) else frame))
            else:
                text.append(tid)
        flush()
        return torch.cat(pieces, dim=1)

    def pick(self, logits):
        return int(self.action_ids[int(logits[0, -1, self.action_ids].argmax())])

    def run(self, frames: np.ndarray, phrases: list[int], first: int, turns: int):
        """Turns first..first+turns-1 of one episode (starting at turn 0 for the history). ms and actions."""
        out = list(self.turns(frames, phrases, first, turns))
        return [m for m, _ in out], [a for _, a in out]

    def turns(self, frames: np.ndarray, phrases: list[int], first: int, turns: int):
        """Yields (ms, actions) for turns first..first+turns-1 (run() as a generator, for lockstep timing)."""
        torch = self.torch
        from transformers import DynamicCache

        a = self.cfg.agent
        cache = cum = None
        generated: list[int] = []
        with torch.no_grad():
            for t in range(first + turns):
                began = time.perf_counter()
                window_first = t - t % a.window_turns
                frame = self.encode(frames[t:t + 1])
                ids = self.dlg.chunk(window_first, t, phrases[t])
                if t == window_first:
                    cache, cum, generated = DynamicCache(), None, []
                    mem_turns = memory_turns(window_first, a.actions_per_turn, a.memory_frames)
                    memory = self.encode(frames[mem_turns]) if mem_turns else None
                    new = self.chunk_embeds(ids, memory, frame)
                # the last reply's ids are re-embedded at the head of the chunk
                # (docs/streamvln_facts.md, "Streaming inference")
                else:
                    new = torch.cat([self.ref.llm.model.embed_tokens(torch.tensor([generated])),
                                     self.chunk_embeds(ids, None, frame)], dim=1)
                cum = new if cum is None else torch.cat([cum, new], dim=1)
                tail = cum[:, cache.get_seq_length():]
                out = self.ref.llm(inputs_embeds=tail, cache=cache, use_cache=True, logits_to_keep=1)
                generated = [self.pick(out.logits)]
                for _ in range(a.actions_per_turn - 1):
                    out = self.ref.llm(input_ids=torch.tensor([[generated[-1]]]), cache=cache,
                                       use_cache=True, logits_to_keep=1)
                    generated.append(self.pick(out.logits))
                if t >= first:
                    ms = 1e3 * (time.perf_counter() - began)
                    yield ms, [self.dlg.action_ids.index(g) for g in generated]


# ---------------------------------------------------------------------------------------------- (c) no reuse

class NoCacheJax:
    """The whole window's context recomputed every turn with a jitted full forward (no KV cache)."""

    def __init__(self, cfg, params, tokenizer, bucket: int):
        import jax

        from streamvln_jax import model as M

        self.cfg, self.params, self.bucket = cfg, params, bucket
        self.dlg = Dialogue(tokenizer, cfg)
        self.embed_table = np.asarray(params["llm"]["embed"])
        self.head = params["llm"]["lm_head"][:, np.asarray(self.dlg.action_ids)]
        self._encode = jax.jit(lambda p, x: M.encode_frames(cfg.model, p, x))
        self._last_logits = jax.jit(self._forward_last)

    def _forward_last(self, params, embeds, length):
        import jax.numpy as jnp

        from streamvln_jax import model as M

        mask = jnp.arange(embeds.shape[1])[None] < length
        hidden = M.decoder_hidden(self.cfg.model, params, embeds, mask)
        return hidden[0, length - 1] @ self.head

    def encode(self, pixels_u8: np.ndarray) -> np.ndarray:
        return np.asarray(self._encode(self.params, pixels_u8))  # normalised inside encode_frames

    def padded(self, n: int) -> int:
        return -(-n // self.bucket) * self.bucket

    def choose(self, context: np.ndarray) -> int:
        n = len(context)
        embeds = np.zeros((1, self.padded(n), context.shape[1]), np.float32)
        embeds[0, :n] = context
        return int(np.argmax(np.asarray(self._last_logits(self.params, embeds, n))))

    def warm_up(self, max_len: int) -> int:
        """Compile the forward for every bucket up to max_len; returns how many programs that was."""
        d = self.embed_table.shape[1]
        sizes = range(self.bucket, self.padded(max_len) + 1, self.bucket)
        for size in sizes:
            self._last_logits(self.params, np.zeros((1, size, d), np.float32), 1).block_until_ready()
        size = self.cfg.model.vision.image_size
        self.encode(np.zeros((1, size, size, 3), np.uint8))
        self.encode(np.zeros((self.cfg.agent.memory_frames, size, size, 3), np.uint8))
        return len(sizes)

    def chunk_rows(self, ids: list[int], memory, frame) -> list[np.ndarray]:
        rows = []
        for tid in ids:
            if self.dlg.is_memory(tid):
                rows.append(memory.reshape(-1, memory.shape[-1]))
            elif self.dlg.is_image(tid):
                rows.append(frame[0])
            else:
                rows.append(self.embed_table[tid][None])
        return rows

    def run(self, frames: np.ndarray, phrases: list[int], turns: int):
        a = self.cfg.agent
        ms, actions = [], []
        rows: list[np.ndarray] = []
        for t in range(turns):
            began = time.perf_counter()
            window_first = t - t % a.window_turns
            frame = self.encode(frames[t:t + 1])
            ids = self.dlg.chunk(window_first, t, phrases[t])
            if t == window_first:
                mem_turns = memory_turns(window_first, a.actions_per_turn, a.memory_frames)
                rows = self.chunk_rows(ids, self.encode(frames[mem_turns]) if mem_turns else None, frame)
            else:
                rows += self.chunk_rows(ids, None, frame)
            chosen = []
            for i in range(a.actions_per_turn):  # each token: the whole context again
                tid = self.dlg.action_ids[self.choose(np.concatenate(rows))]
                chosen.append(tid)
                rows.append(self.embed_table[tid][None])
            ms.append(1e3 * (time.perf_counter() - began))
            actions.append([self.dlg.action_ids.index(g) for g in chosen])
        return ms, actions


def window_length(cfg, tokenizer) -> int:
    """Tokens in the longest window (the memory window): used to size (c)'s buckets."""
    dlg = Dialogue(tokenizer, cfg)
    a, tpf = cfg.agent, cfg.model.tokens_per_frame
    n = 0
    for t in range(WINDOW_TURNS, 2 * WINDOW_TURNS):
        for tid in dlg.chunk(WINDOW_TURNS, t, 0):
            n += a.memory_frames * tpf if dlg.is_memory(tid) else tpf if dlg.is_image(tid) else 1
        n += a.actions_per_turn
    return n + 16  # phrases differ by a few tokens


# ---------------------------------------------------------------------------------------------- CPU mode

def agreement(ours: list, other: list) -> float:
    a, b = np.asarray(ours), np.asarray(other)
    return float((a == b).mean())


def cpu_mode(args) -> dict:
    import torch

    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    torch.set_num_threads(len(os.sched_getaffinity(0)))  # every core this process may use, as XLA's CPU client
    cfg = mid_config(args.layers, args.image_size)
    tokenizer = build_tiny_tokenizer([INSTRUCTION], vocab_size=cfg.model.llm.vocab_size)
    began = time.perf_counter()
    ref, params = shared_weights(cfg, tokenizer)
    print(f"model built in {time.perf_counter() - began:.0f} s; {cfg.model.tokens_per_frame} visual tokens per frame",
          file=sys.stderr, flush=True)
    frames = make_frames(cfg.model.vision.image_size, TIMED_TURNS)
    results = {}

    print("(a) ours, (b) official (torch): one turn each in turn ...", file=sys.stderr, flush=True)
    ms, actions, phrases = lockstep(cfg, params, ref, tokenizer, frames, TIMED_TURNS)
    ours_actions = actions["a"]
    results["a_ours"] = percentiles(ms["a"])
    results["b_official_torch"] = {**percentiles(ms["b"]), "actions_equal_to_a": agreement(ours_actions, actions["b"])}
    results["by_kind"] = {k: turn_kinds(v) for k, v in ms.items()}
    results["load_avg"] = os.getloadavg()
    if not args.skip_no_cache:
        print("(c) no cache reuse ...", file=sys.stderr, flush=True)
        nocache = NoCacheJax(cfg, params, tokenizer, args.bucket)
        began = time.perf_counter()
        programs = nocache.warm_up(window_length(cfg, tokenizer))
        warm_s = time.perf_counter() - began
        ms, c_actions = nocache.run(frames, phrases, TIMED_TURNS)
        results["c_no_cache"] = {**percentiles(ms), "actions_equal_to_a": agreement(ours_actions, c_actions),
                                 "compiled_lengths": programs, "warm_up_s": warm_s}

    if args.batch8 > 0:
        print(f"(a) ours at batch {args.batch8} ...", file=sys.stderr, flush=True)
        ms, _, _ = run_ours(cfg, params, tokenizer, frames, args.batch8, WINDOW_TURNS)
        results["a_ours_batch"] = {"batch": args.batch8, "turns_per_s": args.batch8 * len(ms) / (sum(ms) / 1e3),
                                   **percentiles(ms)}
    return cpu_result(args, cfg, results)


def lockstep(cfg, params, ref, tokenizer, frames, turns: int):
    """Per-turn ms and actions of (a) ours and (b) the official approach, one turn of each in turn, so load drifts
    on a shared machine hit both alike."""
    from streamvln_jax.agent import StreamingAgent

    agents = {"a": our_turns(StreamingAgent(cfg, params, tokenizer, batch_size=1), frames, turns)}
    for gen in agents.values():
        next(gen)  # compiled and warmed up
    official = OfficialTorch(ref, cfg, tokenizer)
    official.run(frames, [0, 0], 0, 2)  # warm-up: a window start and a later turn
    phrases: list[int] = []
    torch_gen = official.turns(frames, phrases, 0, turns)  # reads phrases[t] at turn t: (a) draws it first
    ms = {k: [] for k in (*agents, "b")}
    actions = {k: [] for k in ms}
    for _ in range(turns):
        for key, gen in agents.items():
            m, act, phrase = next(gen)
            ms[key].append(m)
            actions[key].append(act)
            if key == "a":
                phrases.append(phrase)
        m, act = next(torch_gen)
        ms["b"].append(m)
        actions["b"].append(act)
    return ms, actions, phrases


def turn_kinds(ms: list[float]) -> dict:
    """p50 of the window-start turns and of the later turns (turn % WINDOW_TURNS == 0 starts a window)."""
    starts = [m for t, m in enumerate(ms) if t % WINDOW_TURNS == 0]
    later = [m for t, m in enumerate(ms) if t % WINDOW_TURNS]
    return {"window_start_p50_ms": float(np.percentile(starts, 50)), "later_p50_ms": float(np.percentile(later, 50)),
            "whole_p50_ms": float(np.percentile(ms, 50))}


def cpu_result(args, cfg, results: dict) -> dict:
    import jax
    import torch

    a, b = results["a_ours"]["p50_ms"], results["b_official_torch"]["p50_ms"]
    a90, b90 = results["a_ours"]["p90_ms"], results["b_official_torch"]["p90_ms"]
    ratios = {"a_over_b_p50": a / b, "a_over_b_p90": a90 / b90}
    kinds = results["by_kind"]
    ratios["a_over_b_later_p50"] = kinds["a"]["later_p50_ms"] / kinds["b"]["later_p50_ms"]
    ratios["a_over_b_start_p50"] = kinds["a"]["window_start_p50_ms"] / kinds["b"]["window_start_p50_ms"]
    if "c_no_cache" in results:
        c, c90 = results["c_no_cache"]["p50_ms"], results["c_no_cache"]["p90_ms"]
        ratios.update({"a_over_c_p50": a / c, "a_over_c_p90": a90 / c90})
    results["ratios"] = ratios
    return {"mode": "cpu", "device": jax.devices()[0].device_kind, "cpu_count": len(os.sched_getaffinity(0)),
            "torch_threads": torch.get_num_threads(), "layers": args.layers, "image_size": args.image_size,
            "tokens_per_frame": cfg.model.tokens_per_frame, "vocab_size": cfg.model.llm.vocab_size,
            "bucket": args.bucket, "cache_capacity": cfg.agent.cache_capacity, "warm_up": "2 turns of a throwaway episode (a, b); one forward per bucket (c)",
            "timed_turns": TIMED_TURNS, "results": results}


def print_cpu_table(res: dict) -> None:
    r = res["results"]
    depth = f"{res['layers']} layers" + ("" if res["layers"] == 24 else " (reduced from Qwen2-0.5B's 24 by --layers)")
    print(f"Qwen2-0.5B dims, {depth}, vocab {res['vocab_size']}; SigLIP 384 wide x 6 layers at {res['image_size']} px "
          f"({res['tokens_per_frame']} tokens/frame); float32, batch 1, {res['cpu_count']} CPU cores "
          f"(torch threads {res['torch_threads']})")
    print(f"{res['timed_turns']} timed turns = 3 windows; warm-up: {res['warm_up']}; our KV cache "
          f"{res['cache_capacity']} slots; (c) padded to multiples of {res['bucket']}")
    print(f"load average at the end of (a)/(b): {r['load_avg'][0]:.1f}")
    print(f"{'implementation':<48}{'p50 ms':>8}{'p90 ms':>8}{'starts':>8}{'later':>8}{'same actions':>14}")
    names = {"a_ours": ("a", "(a) ours: StreamingAgent.act (jitted, KV cache)"),
             "b_official_torch": ("b", "(b) official: torch DynamicCache + re-embed"),
             "c_no_cache": (None, "(c) no cache reuse: 4 full forwards/turn")}
    for key, (kind, name) in names.items():
        if key not in r:
            continue
        same = f"{r[key]['actions_equal_to_a']:.0%}" if "actions_equal_to_a" in r[key] else "-"
        k = r["by_kind"].get(kind, {})
        starts, later = (f"{k[f]:>8.0f}" if k else f"{'-':>8}" for f in ("window_start_p50_ms", "later_p50_ms"))
        print(f"{name:<48}{r[key]['p50_ms']:>8.0f}{r[key]['p90_ms']:>8.0f}{starts}{later}{same:>14}")
    q = r["ratios"]
    print(f"a/b: p50 {q['a_over_b_p50']:.2f}  p90 {q['a_over_b_p90']:.2f}  later turns p50 {q['a_over_b_later_p50']:.2f}"
          f"  window starts p50 {q['a_over_b_start_p50']:.2f}")
    if "a_over_c_p50" in q:
        print(f"a/c: p50 {q['a_over_c_p50']:.2f}  p90 {q['a_over_c_p90']:.2f}")
    if "a_ours_batch" in r:
        x = r["a_ours_batch"]
        print(f"ours at batch {x['batch']}: {x['turns_per_s']:.2f} turns/s over one 8-turn window "
              f"(p50 {x['p50_ms']:.0f} ms per batched turn)")


# ---------------------------------------------------------------------------------------------- GPU 7B mode

def gpu_7b_mode(args) -> dict:
    import jax
    import jax.numpy as jnp

    from streamvln_jax.agent import StreamingAgent, agent_step
    from streamvln_jax.config import load_config
    from streamvln_jax.model import abstract_params, count_params, init_params
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer

    cfg = load_config(ROOT / "configs" / "streamvln_7b.yaml")
    tokenizer = build_tiny_tokenizer([INSTRUCTION], vocab_size=1024)  # ids < 1024 in the 152064-row vocab
    size = cfg.model.vision.image_size
    init = jax.jit(lambda key: init_params(cfg.model, key, scale=0.02))  # bf16 (param_dtype) on the device
    out = {"mode": "gpu-7b", "device": jax.devices()[0].device_kind, "dry_run": args.dry_run}
    if args.dry_run:
        params = jax.eval_shape(init, jax.random.key(0))
        assert jax.tree.map(lambda a, b: (a.shape, a.dtype) == (b.shape, b.dtype), params,
                            abstract_params(cfg.model)) == jax.tree.map(lambda _: True, params)
        out["params_b"] = count_params(params) / 1e9
        for batch in (1, args.batch):
            agent = StreamingAgent(cfg, params, tokenizer, batch_size=batch)
            state = jax.eval_shape(agent.initial_state)
            pixels = jax.ShapeDtypeStruct((batch, size, size, 3), jnp.uint8)
            rows = jax.ShapeDtypeStruct((batch,), jnp.bool_)
            actions = jax.eval_shape(functools.partial(agent_step, agent.static), params, state, pixels,
                                     rows).actions
            cache_gb = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state.cache)) / 1e9
            out[f"batch{batch}"] = {"actions_shape": list(actions.shape), "cache_gb": cache_gb,
                                    "window_tokens": agent.static.window_tokens}
        return out
    began = time.perf_counter()
    params = jax.block_until_ready(init(jax.random.key(0)))
    out["init_s"] = time.perf_counter() - began
    out["params_b"] = count_params(params) / 1e9
    frames = make_frames(size, TIMED_TURNS)
    ms, _, _ = run_ours(cfg, params, tokenizer, frames, 1, TIMED_TURNS)
    out["batch1"] = percentiles(ms)
    ms, _, _ = run_ours(cfg, params, tokenizer, frames, args.batch, WINDOW_TURNS)
    out[f"batch{args.batch}"] = {"turns_per_s": args.batch * len(ms) / (sum(ms) / 1e3), **percentiles(ms)}
    return out


def print_gpu_table(res: dict, batch: int) -> None:
    print(f"StreamVLN 7B shapes, random bf16 weights ({res['params_b']:.2f} B params) on {res['device']}")
    if res["dry_run"]:
        for key in ("batch1", f"batch{batch}"):
            x = res[key]
            print(f"  dry run {key}: actions {x['actions_shape']}, KV cache {x['cache_gb']:.2f} GB, "
                  f"window {x['window_tokens']} tokens")
        return
    x = res["batch1"]
    print(f"batch 1: p50 {x['p50_ms']:.1f} ms, p90 {x['p90_ms']:.1f} ms per turn (paper: 270 ms on an RTX 4090)")
    y = res[f"batch{batch}"]
    print(f"batch {batch}: {y['turns_per_s']:.1f} turns/s (p50 {y['p50_ms']:.0f} ms per batched turn)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=24, help="Qwen2 layers of the CPU model (0.5B has 24)")
    parser.add_argument("--image-size", type=int, default=224, help="SigLIP input px (14 px patches)")
    parser.add_argument("--bucket", type=int, default=256, help="(c): pad the context to multiples of this")
    parser.add_argument("--batch8", type=int, default=8, help="batch for our agent's turns/s (0: skip)")
    parser.add_argument("--skip-no-cache", action="store_true", help="skip (c), the no-cache-reuse baseline")
    parser.add_argument("--gpu-7b", action="store_true", help="7B shapes, random bf16 weights on the device")
    parser.add_argument("--batch", type=int, default=32, help="--gpu-7b: batch for turns/s")
    parser.add_argument("--dry-run", action="store_true", help="--gpu-7b: build shapes with jax.eval_shape only")
    parser.add_argument("--json", default=None, help="write the results here (default runs/bench/bench_agent_*.json)")
    args = parser.parse_args(argv)
    if args.dry_run and not args.gpu_7b:
        parser.error("--dry-run goes with --gpu-7b")
    if args.gpu_7b:
        res = gpu_7b_mode(args)
        print_gpu_table(res, args.batch)
    else:
        res = cpu_mode(args)
        print_cpu_table(res)
    path = Path(args.json or ROOT / "runs" / "bench" / f"bench_agent_{res['mode']}{'_dry' if args.dry_run else ''}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
