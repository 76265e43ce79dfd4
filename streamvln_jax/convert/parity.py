"""Compare a converted checkpoint with transformers' PyTorch modules holding the source weights.

`streamvln-jax parity CKPT_SRC CKPT_DST`: the PyTorch checkpoint (CKPT_SRC, loaded into transformers' SigLIP and
Qwen2 plus the LLaVA projector and pooling) and the converted one (CKPT_DST, our JAX model, float32 compute) run
on the same random frames and a sequence of >= 512 tokens (text with the frames' visual tokens spliced in).
Prints the relative errors ||ours - ref|| / ||ref|| and the argmax agreement; exits 1 past the tolerance.
"""

from __future__ import annotations

import argparse

# Relative-error tolerance by the converted params' dtype: float32 must match; bfloat16 rounds every weight.
TOLERANCE = {"float32": 1e-4, "bfloat16": 5e-2}
MIN_ARGMAX_AGREEMENT = {"float32": 0.99, "bfloat16": 0.8}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", metavar="CKPT_SRC", help="PyTorch checkpoint folder (config.json + safetensors)")
    parser.add_argument("dst", metavar="CKPT_DST", help="converted checkpoint folder (streamvln-jax convert)")
    parser.add_argument("--frames", type=int, default=2, help="random frames spliced into the sequence")
    parser.add_argument("--tokens", type=int, default=512, help="sequence length (>= 512 exercises RoPE)")
    parser.add_argument("--seed", type=int, default=0)


def _require_torch():
    try:
        import torch  # noqa: F401
    except ImportError:
        from streamvln_jax.errors import UserError

        raise UserError("parity needs PyTorch (the reference): pip install -e '.[test]'") from None


def source_state_dict(src_dir, cfg) -> dict:
    """The source tensors the reference modules need, under LLaVA-layout names, float32, vocab sliced to cfg."""
    import numpy as np

    from streamvln_jax.convert.converter import _open_safetensors, _tie_lm_head
    from streamvln_jax.convert.source import open_source

    src = open_source(src_dir)
    _tie_lm_head(src)
    by_file: dict = {}
    for llava_name, info in src.tensors.items():
        by_file.setdefault(info.file, []).append((llava_name, info))
    out = {}
    for path, items in by_file.items():
        with _open_safetensors(path) as f:
            for llava_name, info in items:
                array = f.get_tensor(info.name)
                if llava_name in ("model.embed_tokens.weight", "lm_head.weight"):
                    # padded vocabulary rows (docs/streamvln_facts.md, "Checkpoint layouts")
                    array = array[: cfg.llm.vocab_size]
                out[llava_name] = np.asarray(array, np.float32)
    return out


def make_inputs(cfg, frames: int, tokens: int, seed: int):
    """Random frames in [-1, 1] and a token sequence; the visual tokens go at `start` (after some text)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    size = cfg.vision.image_size
    pixels = rng.uniform(-1, 1, (frames, size, size, 3)).astype(np.float32)
    num_text = max(tokens - frames * cfg.tokens_per_frame, 16)
    ids = rng.integers(0, cfg.llm.vocab_size, (1, num_text)).astype(np.int32)
    start = min(32, num_text)
    return pixels, ids, start


def compare(src_dir, dst_dir, frames: int = 2, tokens: int = 512, seed: int = 0) -> dict:
    """Relative errors of SigLIP hidden states, encode_frames and logits, and the logits' argmax agreement."""
    import dataclasses

    import jax
    import numpy as np

    from streamvln_jax import model as M
    from streamvln_jax.convert.reference import Reference, rel_err

    cfg, params = M.load_pretrained(dst_dir, dtype="float32")
    stored_dtype = cfg.param_dtype
    cfg = dataclasses.replace(cfg, dtype="float32", param_dtype="float32")
    ref = Reference.from_state_dict(cfg, source_state_dict(src_dir, cfg))
    pixels, ids, start = make_inputs(cfg, frames, tokens, seed)

    with jax.default_matmul_precision("highest"):
        ours_vision = np.asarray(jax.jit(lambda p, x: M.vision_tower(cfg, p, x))(params, pixels))
        ours_visual = np.asarray(jax.jit(lambda p, x: M.encode_frames(cfg, p, x))(params, pixels))
        ref_visual = ref.encode_frames(pixels)

        def spliced(text_embeds, visual):
            flat = visual.reshape(1, -1, visual.shape[-1])
            return np.concatenate([text_embeds[:, :start], flat, text_embeds[:, start:]], axis=1)

        ours_embeds = spliced(np.asarray(M.embed_tokens(cfg, params, ids)), ours_visual)
        ref_embeds = spliced(ref.embed(ids), ref_visual)
        ours_logits = np.asarray(jax.jit(lambda p, e: M.lm_logits(cfg, p, e))(params, ours_embeds))
    ref_logits = ref.logits(ref_embeds)
    return {
        "stored_dtype": stored_dtype,
        "sequence_length": int(ours_embeds.shape[1]),
        "siglip_hidden": rel_err(ours_vision, ref.vision_hidden(pixels)),
        "encode_frames": rel_err(ours_visual, ref_visual),
        "embeddings": rel_err(ours_embeds, ref_embeds),
        "logits": rel_err(ours_logits, ref_logits),
        "argmax_agreement": float(np.mean(ours_logits.argmax(-1) == ref_logits.argmax(-1))),
    }


def format_table(result: dict) -> tuple[list[str], bool]:
    dtype = result["stored_dtype"]
    tol, min_agree = TOLERANCE.get(dtype, 5e-2), MIN_ARGMAX_AGREEMENT.get(dtype, 0.8)
    lines = [f"parity: converted params {dtype}, compute float32, sequence {result['sequence_length']} tokens",
             f"{'quantity':<26}{'value':>12}  {'limit':>10}  ok"]
    ok_all = True
    for key in ("siglip_hidden", "encode_frames", "embeddings", "logits"):
        ok = result[key] <= tol
        ok_all &= ok
        lines.append(f"{key + ' rel. error':<26}{result[key]:>12.3e}  {'<= ' + format(tol, '.0e'):>10}  "
                     f"{'yes' if ok else 'NO'}")
    ok = result["argmax_agreement"] >= min_agree
    ok_all &= ok
    lines.append(f"{'argmax agreement':<26}{result['argmax_agreement']:>12.4f}  {'>= ' + str(min_agree):>10}  "
                 f"{'yes' if ok else 'NO'}")
    return lines, ok_all


def run(args: argparse.Namespace) -> int:
    _require_torch()
    result = compare(args.src, args.dst, frames=args.frames, tokens=args.tokens, seed=args.seed)
    lines, ok = format_table(result)
    print("\n".join(lines))
    return 0 if ok else 1
