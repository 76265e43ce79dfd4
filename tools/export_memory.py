"""Peak memory of `streamvln-jax export` on a Qwen2-0.5B-wide checkpoint of random weights (docs/convert.md).

    python tools/export_memory.py                       # builds /tmp/export_memory/{src,ckpt}, exports twice
    python tools/export_memory.py --workdir DIR --keep  # elsewhere; keep the folders

The source is `make-tiny --size mid --dtype bfloat16` (Qwen2-0.5B's LLM with a small SigLIP: 642 M params,
written shard by shard) converted by `convert` (bfloat16). Each export runs in its own process; its peak RSS
is read from that process alone (os.wait4), next to a process that only imports the same modules, and to the
sizes that bound it: the largest shard written, the largest param leaf (a stacked layer group, read whole) and
the largest single tensor.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

GB = 1e9
IMPORTS = "import jax, orbax.checkpoint, safetensors, transformers, streamvln_jax.convert.export"


def run_measured(argv: list[str]) -> float:
    """Run argv to completion; its own peak RSS in GB (Linux ru_maxrss is in KiB)."""
    proc = subprocess.Popen(argv)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(argv)} failed")
    return usage.ru_maxrss * 1024 / GB


def largest_leaf_and_tensor(ckpt: Path) -> tuple[float, float]:
    import numpy as np

    from streamvln_jax.convert.mapping import targets
    from streamvln_jax.model import load_model_config
    from streamvln_jax.model.params import abstract_params

    cfg = load_model_config(ckpt)
    itemsize = np.dtype(abstract_params(cfg)["llm"]["embed"].dtype).itemsize
    tensors = [itemsize * int(np.prod(t.source_shape)) for t in targets(cfg)]
    leaves = [size * len(t.sources) for size, t in zip(tensors, targets(cfg))]
    return max(leaves) / GB, max(tensors) / GB


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default="/tmp/export_memory")
    parser.add_argument("--keep", action="store_true", help="keep the folders")
    args = parser.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    cli = [sys.executable, "-m", "streamvln_jax.cli"]
    src, ckpt = work / "src", work / "ckpt"
    if not ckpt.is_dir():
        subprocess.run([*cli, "make-tiny", str(src), "--size", "mid", "--dtype", "bfloat16", "--overwrite"],
                       check=True)
        subprocess.run([*cli, "convert", str(src), str(ckpt), "--no-progress", "--overwrite"], check=True)
    base = run_measured([sys.executable, "-c", IMPORTS])
    leaf, tensor = largest_leaf_and_tensor(ckpt)
    print(f"checkpoint {ckpt}: largest param leaf {leaf:.3f} GB, largest tensor {tensor:.3f} GB; "
          f"a process importing the exporter's modules peaks at {base:.2f} GB")
    print("| command | shards | largest shard | peak RSS | peak - imports |")
    print("|---|---|---|---|---|")
    for layout, shard_gb in (("onevision", 5.0), ("streamvln", 0.3)):
        dst = work / f"out-{layout}"
        argv = ["export", str(ckpt), str(dst), "--layout", layout, "--max-shard-gb", str(shard_gb), "--no-progress",
                "--overwrite"]
        peak = run_measured([*cli, *argv])
        shards = sorted(dst.glob("*.safetensors"))
        largest = max(f.stat().st_size for f in shards) / GB
        print(f"| `streamvln-jax {' '.join(argv[:-2]).replace(str(work), '$W')}` | {len(shards)} | {largest:.3f} GB "
              f"| {peak:.2f} GB | {peak - base:.2f} GB |")
        json.loads((dst / "config.json").read_text())  # written and readable
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
