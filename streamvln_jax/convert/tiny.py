"""Write a random checkpoint folder in a PyTorch layout (config.json + safetensors + a tiny tokenizer).

`streamvln-jax make-tiny DST [--layout LAYOUT] [--size tiny|mid] [--seed S]`.
Sizes: `tiny` is configs/tiny.yaml's model (112 px frames); `mid` has Qwen2-0.5B's LLM dims and a small SigLIP.
Layouts (docs/convert.md): llava, hf_legacy and hf4_state_dict are written with numpy + safetensors under those
names; hf5 and hf5_state_dict by the installed transformers (save_pretrained / save_file of its state_dict).
Optionally sharded with model.safetensors.index.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

SIZE_CHOICES = ("tiny", "mid")
DEFAULT_SHARDS = {"tiny": 1, "mid": 4}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dst", metavar="DST", help="folder to write (must not exist unless --overwrite)")
    from streamvln_jax.convert.mapping import LAYOUTS

    parser.add_argument("--layout", choices=LAYOUTS, default="llava",
                        help="tensor names: LLaVA/StreamVLN, or a transformers LlavaOnevision layout")
    parser.add_argument("--size", choices=SIZE_CHOICES, default="tiny",
                        help="tiny: configs/tiny.yaml; mid: Qwen2-0.5B dims + small SigLIP (about 0.65 B params)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="stored tensor dtype")
    parser.add_argument("--shards", type=int, default=None,
                        help="number of safetensors files (default 1 for tiny, 4 for mid); >1 writes an index")
    parser.add_argument("--overwrite", action="store_true", help="replace DST if it exists")


def run(args: argparse.Namespace) -> int:
    from streamvln_jax.convert.tiny_writer import write_tiny_torch_checkpoint

    shards = args.shards if args.shards is not None else DEFAULT_SHARDS[args.size]
    cfg = write_tiny_torch_checkpoint(args.dst, layout=args.layout, size=args.size, seed=args.seed,
                                      dtype=args.dtype, shards=shards, overwrite=args.overwrite)
    v, c = cfg.vision, cfg.llm
    files = len(list(Path(args.dst).glob("*.safetensors")))
    print(f"wrote {args.dst}: {args.layout} layout, {args.size} size, {files} file(s), {args.dtype}; "
          f"vision {v.num_layers}x{v.hidden_size} @ {v.image_size}px, llm {c.num_layers}x{c.hidden_size}, "
          f"vocab {c.vocab_size}")
    return 0
