"""Convert a PyTorch (safetensors) checkpoint folder into our checkpoint folder (model.yaml + params/ + tokenizer).

Memory: tensors are read one at a time (file by file) and written into one preallocated numpy buffer per param
(stacked layers included), so the peak is about one copy of the model in the target dtype.
The destination is written into a temporary folder beside it and renamed at the end; on any error the
temporary folder is removed and an existing destination is left untouched.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from streamvln_jax.config import ModelConfig
from streamvln_jax.convert.mapping import Target, targets
from streamvln_jax.convert.source import CONFIG_FILE, Source, infer_model_config, open_source
from streamvln_jax.errors import UserError
from streamvln_jax.text.tokenizer import copy_tokenizer_files

# rows beyond the config vocab are sliced off (docs/streamvln_facts.md, "Checkpoint layouts")
VOCAB_PATHS = (("llm", "embed"), ("llm", "lm_head"))
DTYPES = ("bfloat16", "float32")
WEIGHT_DTYPES = ("F64", "F32", "F16", "BF16")  # safetensors dtypes a converted tensor may have


@dataclasses.dataclass
class ConvertReport:
    config: ModelConfig
    layout: str
    unused: list[str]  # source tensors (or parts) not converted
    notes: list[str]
    copied: list[str]  # tokenizer files copied
    num_tensors: int


@dataclasses.dataclass(frozen=True)
class _Read:
    """One source tensor to read: where it goes (target index, layer index) and how many rows to keep."""
    target: int
    layer: int
    name: str  # LLaVA-layout name
    rows: int | None  # keep only the first rows (vocab slicing), or all


def numpy_dtype(dtype: str):
    if dtype == "bfloat16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(dtype)


def _tie_lm_head(src: Source) -> None:
    """Qwen2 configs with tie_word_embeddings read lm_head from the embedding (StreamVLN's 7B is untied)."""
    text = src.config.get("text_config") or src.config
    if "lm_head.weight" not in src.tensors and text.get("tie_word_embeddings") and "model.embed_tokens.weight" in src.tensors:
        src.tensors["lm_head.weight"] = src.tensors["model.embed_tokens.weight"]
        src.notes.append("tie_word_embeddings: lm_head taken from the token embedding")


def plan_reads(src: Source, cfg: ModelConfig) -> tuple[list[Target], list[_Read], list[str]]:
    """Check every needed tensor (present, right shape) from the headers alone; return what to read and the
    unused names. Raises UserError naming the first missing or mis-shaped tensor."""
    plan = targets(cfg)
    reads: list[_Read] = []
    used: set[str] = set()
    unused: list[str] = []
    for ti, t in enumerate(plan):
        for layer, name in enumerate(t.sources):
            if name not in src.tensors:
                raise UserError(f"{src.folder}: tensor {src.source_name(name)} is missing")
            info = src.tensors[name]
            if info.dtype not in WEIGHT_DTYPES:
                raise UserError(f"{info.file}: tensor {info.name} has dtype {info.dtype}, which cannot hold weights "
                                f"(expected one of {', '.join(WEIGHT_DTYPES)})")
            expected, rows = t.source_shape, None
            if t.path in VOCAB_PATHS and len(info.shape) == 2 and info.shape[0] > expected[0] == cfg.llm.vocab_size:
                rows = expected[0]
                if info.name not in used:
                    unused.append(f"{info.name} rows {rows}..{info.shape[0] - 1} (padded vocabulary)")
                found = (rows, *info.shape[1:])
            else:
                found = info.shape
            if tuple(found) != tuple(expected):
                raise UserError(f"{info.file}: tensor {info.name} has shape {list(info.shape)}, expected "
                                f"{list(expected)}")
            used.add(info.name)
            reads.append(_Read(ti, layer, name, rows))
    unused += sorted({info.name for info in src.tensors.values()} - used)
    return plan, reads, unused


def _set_path(tree: dict, path: tuple[str, ...], value) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def _spec_shapes(cfg: ModelConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
    from streamvln_jax.model.params import ParamSpec, param_specs

    out = {}

    def walk(node, prefix):
        for k, v in node.items():
            if isinstance(v, ParamSpec):
                out[(*prefix, k)] = v.shape
            else:
                walk(v, (*prefix, k))

    walk(param_specs(cfg), ())
    return out


@contextlib.contextmanager
def _open_safetensors(path: Path):
    from safetensors import safe_open

    try:
        handle = safe_open(str(path), framework="np")
    except Exception as e:  # safetensors raises its own error types
        raise UserError(f"{path}: unreadable safetensors file ({type(e).__name__}: {e})") from None
    with handle as f:
        yield f


def _load_tensor(f, path: Path, name: str, rows: int | None) -> np.ndarray:
    try:
        value = np.asarray(f.get_slice(name)[:rows] if rows is not None else f.get_tensor(name))
    except Exception as e:  # truncated data, I/O errors: name the file and tensor
        raise UserError(f"{path}: cannot read tensor {name} ({type(e).__name__}: {e})") from None
    # One float64 sum is finite exactly when every value is (float32 or narrower weights cannot overflow it:
    # n * 3.4e38 << 1.8e308), and it costs no array of flags.
    if not math.isfinite(value.sum(dtype=np.float64)):
        bad = int(np.count_nonzero(~np.isfinite(value)))
        raise UserError(f"{path}: tensor {name} holds {bad} NaN/Inf values (of {value.size}); a corrupt or "
                        "diverged checkpoint")
    return value


def read_params(src: Source, cfg: ModelConfig, plan: list[Target], reads: list[_Read], dtype: str,
                progress: bool = True) -> dict:
    """Fill one preallocated buffer per param, streaming the source file by file, tensor by tensor."""
    from tqdm import tqdm

    shapes = _spec_shapes(cfg)
    if set(shapes) != {t.path for t in plan}:
        raise AssertionError("converter targets do not cover the params tree (mapping.targets vs params.py)")
    np_dtype = numpy_dtype(dtype)
    buffers = {t.path: np.empty(shapes[t.path], np_dtype) for t in plan}
    by_file: dict[Path, list[_Read]] = {}
    for r in reads:
        by_file.setdefault(src.tensors[r.name].file, []).append(r)
    with tqdm(total=len(reads), desc="convert", unit="tensor", disable=not progress) as bar:
        for path in src.files:
            if path not in by_file:
                continue
            with _open_safetensors(path) as f:
                for r in by_file[path]:
                    t = plan[r.target]
                    value = t.transform(_load_tensor(f, path, src.tensors[r.name].name, r.rows))
                    if t.stacked:
                        buffers[t.path][r.layer] = value
                    else:
                        buffers[t.path][...] = value
                    del value
                    bar.update()
    return _to_host_jax_arrays(buffers)


def _to_host_jax_arrays(buffers: dict) -> dict:
    """numpy buffers -> CPU jax arrays, one at a time (each buffer is freed after its copy). Orbax copies numpy
    leaves again before writing; jax leaves it reads in place."""
    import jax

    cpu = jax.local_devices(backend="cpu")[0]
    params: dict = {}
    for path in list(buffers):
        _set_path(params, path, jax.device_put(buffers.pop(path), cpu))
    return params


def save_checkpoint(folder: Path, cfg: ModelConfig, params: dict) -> None:
    """The folder `model.checkpoint.save_pretrained` writes (model.yaml + params/ with orbax's
    StandardCheckpointHandler), but with at most 1 GB being written at once: orbax's default (96 GB) lets it
    hold a second host copy of a 7B model."""
    import orbax.checkpoint as ocp
    import yaml

    from streamvln_jax.config import to_dict
    from streamvln_jax.model.checkpoint import MODEL_CONFIG_FILE, PARAMS_DIR

    with open(folder / MODEL_CONFIG_FILE, "w") as f:
        yaml.safe_dump(to_dict(cfg), f, sort_keys=False)
    with ocp.Checkpointer(ocp.StandardCheckpointHandler(save_concurrent_gb=1)) as ckpt:
        ckpt.save((folder / PARAMS_DIR).absolute(), args=ocp.args.StandardSave(params))


def _check_destination(src_dir: Path, dst: Path, overwrite: bool) -> None:
    if dst.resolve() == src_dir.resolve():
        raise UserError(f"{dst}: the destination is the source folder")
    if dst.exists() and not overwrite:
        raise UserError(f"{dst}: already exists (pass --overwrite to replace it)")
    if not dst.parent.is_dir():
        raise UserError(f"{dst.parent}: destination parent folder not found")


def make_temp_dir(dst: Path) -> Path:
    """An empty folder beside dst (same file system, so the final rename is atomic), with the usual mode."""
    tmp = Path(tempfile.mkdtemp(prefix=dst.name + ".tmp-", dir=dst.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700
    return tmp


def replace_dir(tmp: Path, dst: Path) -> None:
    """Move tmp to dst; an existing dst is moved aside first and removed only after the rename succeeded."""
    old = None
    if dst.exists():
        old = Path(tempfile.mkdtemp(prefix=dst.name + ".old-", dir=dst.parent))
        os.rmdir(old)
        os.rename(dst, old)
    try:
        os.rename(tmp, dst)
    except OSError:
        if old is not None:
            os.rename(old, dst)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def convert(src_dir: str | os.PathLike, dst: str | os.PathLike, dtype: str = "bfloat16", overwrite: bool = False,
            progress: bool = True, log: Callable[[str], None] | None = None) -> ConvertReport:
    """Convert the checkpoint folder src_dir into dst (see the module docstring). Returns what was done."""
    if dtype not in DTYPES:
        raise UserError(f"--dtype {dtype!r}: expected one of {', '.join(DTYPES)}")
    src_dir, dst = Path(src_dir), Path(dst)
    _check_destination(src_dir, dst, overwrite)
    src = open_source(src_dir)
    _tie_lm_head(src)
    cfg = infer_model_config(src, dtype)
    plan, reads, unused = plan_reads(src, cfg)
    if log:
        log(f"{src_dir}: {src.layout} layout, {len(src.files)} file(s), {len(src.tensors)} tensors "
            f"(read dims from {CONFIG_FILE} and tensor shapes)")
    tmp = make_temp_dir(dst)
    try:
        params = read_params(src, cfg, plan, reads, dtype, progress)
        save_checkpoint(tmp, cfg, params)
        del params
        copied = copy_tokenizer_files(src_dir, tmp)
        replace_dir(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ConvertReport(config=cfg, layout=src.layout, unused=unused, notes=src.notes, copied=copied,
                         num_tensors=len(reads))
