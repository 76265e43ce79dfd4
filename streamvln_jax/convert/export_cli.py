"""Export a checkpoint (ours or trained) to a PyTorch layout that the official code or transformers loads.

`streamvln-jax export CHECKPOINT DST --layout streamvln|onevision [--dtype bfloat16|float32]`. CHECKPOINT is a
folder `load_pretrained` reads (from `convert` or `train`). DST gets sharded safetensors with their index,
the layout's config.json, the tokenizer files and generation_config.json; it is written atomically.
"""

from __future__ import annotations

import argparse

MAX_SHARD_GB = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from streamvln_jax.convert.export import DTYPES, EXPORT_LAYOUTS

    parser.add_argument("checkpoint", metavar="CHECKPOINT", help="our checkpoint folder (model.yaml + params/)")
    parser.add_argument("dst", metavar="DST", help="output folder (written atomically)")
    parser.add_argument("--layout", choices=tuple(EXPORT_LAYOUTS), required=True,
                        help="streamvln: the LLaVA/StreamVLN release layout; onevision: transformers' "
                             "LlavaOnevisionForConditionalGeneration (llava-hf names)")
    parser.add_argument("--dtype", choices=DTYPES, default=None,
                        help="dtype of the written tensors (default: the checkpoint's)")
    parser.add_argument("--max-shard-gb", type=float, default=MAX_SHARD_GB,
                        help=f"largest safetensors file, in GB (default {MAX_SHARD_GB:g})")
    parser.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from streamvln_jax.convert.export import export
    from streamvln_jax.errors import UserError

    if args.max_shard_gb <= 0:
        raise UserError(f"--max-shard-gb {args.max_shard_gb:g}: must be > 0")
    report = export(args.checkpoint, args.dst, args.layout, dtype=args.dtype, overwrite=args.overwrite,
                    max_shard_bytes=int(args.max_shard_gb * 1e9), progress=not args.no_progress)
    c = report.config.llm
    print(f"exported {report.num_tensors} tensors ({args.layout} layout, {report.dtype}) -> {args.dst}: "
          f"{len(report.files)} file(s); vocab {c.vocab_size} rows; "
          f"{'tied' if report.tied else 'untied'} lm_head")
    print(f"  tokenizer files: {', '.join(report.copied) if report.copied else 'none'}")
    for note in report.notes:
        print(f"  note: {note}")
    return 0
