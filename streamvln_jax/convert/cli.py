"""Convert a PyTorch (safetensors) checkpoint to our orbax checkpoint folder.

`streamvln-jax convert SRC DST [--dtype bfloat16|float32] [--overwrite]`. SRC holds config.json and safetensors
(one file, or shards with model.safetensors.index.json) in the LLaVA/StreamVLN layout or a transformers
LlavaOnevision layout (detected from the tensor names). DST gets model.yaml, params/ and the tokenizer files.
"""

from __future__ import annotations

import argparse

MAX_LISTED = 20


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", metavar="SRC", help="PyTorch checkpoint folder (config.json + *.safetensors)")
    parser.add_argument("dst", metavar="DST", help="output folder (written atomically)")
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16",
                        help="dtype of the stored params (default bfloat16, as the model runs)")
    parser.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _summary(report, dst: str) -> list[str]:
    v, c = report.config.vision, report.config.llm
    lines = [
        f"converted {report.num_tensors} tensors ({report.layout} layout) -> {dst} ({report.config.param_dtype})",
        f"  vision: {v.num_layers} layers, width {v.hidden_size}, mlp {v.intermediate_size}, {v.num_heads} heads, "
        f"patch {v.patch_size}, {v.image_size} px ({v.grid}x{v.grid} grid)",
        f"  llm: {c.num_layers} layers, width {c.hidden_size}, mlp {c.intermediate_size}, {c.num_heads} heads / "
        f"{c.num_kv_heads} kv heads x {c.head_dim}, vocab {c.vocab_size}, rope_theta {c.rope_theta:g}",
        f"  tokenizer files: {', '.join(report.copied) if report.copied else 'none found in SRC'}",
    ]
    lines += [f"  note: {n}" for n in report.notes]
    if report.unused:
        lines.append(f"  unused ({len(report.unused)}, not converted):")
        lines += [f"    {name}" for name in report.unused[:MAX_LISTED]]
        if len(report.unused) > MAX_LISTED:
            lines.append(f"    ... and {len(report.unused) - MAX_LISTED} more")
    return lines


def run(args: argparse.Namespace) -> int:
    from streamvln_jax.convert.converter import convert

    report = convert(args.src, args.dst, dtype=args.dtype, overwrite=args.overwrite, progress=not args.no_progress,
                     log=print)
    print("\n".join(_summary(report, args.dst)))
    return 0
