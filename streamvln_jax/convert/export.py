"""Export our checkpoint folder (model.yaml + params/ + tokenizer) to a PyTorch layout: the inverse of `convert`.

Layouts: `streamvln` writes the LLaVA / StreamVLN release names and config (what the official code loads);
`onevision` the llava-hf hub names with transformers' own LlavaOnevisionConfig (what
`LlavaOnevisionForConditionalGeneration.from_pretrained` loads). Names and tensor transforms are the converter's
(`mapping.targets`, `mapping.PREFIXES`), run backwards.

Memory: each tensor (one layer of a stacked param) is read by itself from the orbax checkpoint's TensorStore
array and written into its shard as soon as it is made, behind a header computed up front, so the peak is
about one tensor and its transposed copy, whatever the shard size. The destination is written into a
temporary folder beside it and renamed at the end.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import struct
from pathlib import Path
from typing import Callable

import numpy as np

from streamvln_jax.config import ModelConfig, read_json_object
from streamvln_jax.convert.converter import (
    DTYPES,
    _check_destination,
    make_temp_dir,
    numpy_dtype,
    replace_dir,
)
from streamvln_jax.convert.mapping import VISION_PREFIX, Target, from_llava_name, targets
from streamvln_jax.convert.source import CONFIG_FILE, INDEX_FILE, SINGLE_FILE, SO400M_HEADS
from streamvln_jax.convert.tiny_writer import config_json, onevision_config, write_generation_config
from streamvln_jax.errors import UserError

# --layout -> the converter's layout whose names it writes (docs/convert.md, "export")
EXPORT_LAYOUTS = {"streamvln": "llava", "onevision": "hf_legacy"}
DEFAULT_MAX_SHARD_BYTES = 5 * 10**9  # transformers' save_pretrained default ("5GB") in 4.x
SAFETENSORS_DTYPES = {"bfloat16": "BF16", "float32": "F32"}
GENERATION_CONFIG = "generation_config.json"
SO400M_TOWER = "google/siglip-so400m-patch14-384"


@dataclasses.dataclass(frozen=True)
class PlannedTensor:
    """One tensor of the export: its name in the layout, torch shape, and where its values come from."""
    name: str
    shape: tuple[int, ...]
    target: Target | None  # None: a tensor our model has no param for (filled with `fill`)
    layer: int = 0
    fill: float = 0.0


@dataclasses.dataclass
class ExportReport:
    config: ModelConfig
    layout: str
    dtype: str
    files: list[str]  # safetensors files written
    num_tensors: int
    tied: bool  # tie_word_embeddings written (lm_head equals the embedding), lm_head.weight omitted
    copied: list[str]  # tokenizer files copied
    notes: list[str]


class ParamReader:
    """Reads one layer of a param (or a whole unstacked param) of our orbax checkpoint at a time, through the
    TensorStore array orbax wrote for that leaf (orbax's own read spec), cast as `load_pretrained` casts."""

    def __init__(self, params_dir: Path, cfg: ModelConfig):
        import orbax.checkpoint as ocp

        from streamvln_jax.model.params import abstract_params

        self.params_dir, self.abstract = params_dir, abstract_params(cfg)
        meta = read_json_object(params_dir / "_METADATA")
        self.context = ocp.type_handlers.get_ts_context(use_ocdbt=bool(meta.get("use_ocdbt", True)))
        self.info = dict(parent_dir=params_dir, is_ocdbt_checkpoint=bool(meta.get("use_ocdbt", True)),
                         use_zarr3=bool(meta.get("use_zarr3", False)), ts_context=self.context)
        self.arrays: dict[tuple[str, ...], object] = {}

    def _array(self, path: tuple[str, ...]):
        if path not in self.arrays:
            import orbax.checkpoint as ocp
            import tensorstore as ts

            info = ocp.type_handlers.ParamInfo(name=".".join(path), **self.info)
            spec = ocp.type_handlers.get_json_tspec_read(info, use_ocdbt=self.info["is_ocdbt_checkpoint"])
            try:
                self.arrays[path] = ts.open(spec, context=self.context).result()
            except Exception as e:  # tensorstore's own error types: name the folder and the param
                first = (str(e).strip().splitlines() or [""])[0]
                raise UserError(f"{self.params_dir}: cannot read param {'.'.join(path)} "
                                f"({type(e).__name__}: {first})") from None
        return self.arrays[path]

    def read(self, path: tuple[str, ...], index=()) -> np.ndarray:
        """params[path][index] as `load_pretrained` gives it (the config's param dtype)."""
        spec = self.abstract
        for key in path:
            spec = spec[key]
        array = self._array(path)
        if tuple(array.shape) != tuple(spec.shape):
            raise UserError(f"{self.params_dir}: param {'.'.join(path)} has shape {list(array.shape)}, model.yaml "
                            f"expects {list(spec.shape)}")
        return np.asarray(array[index].read().result()).astype(spec.dtype, copy=False)


def plan_tensors(cfg: ModelConfig, layout: str, tied: bool) -> list[PlannedTensor]:
    """Every tensor the export writes, leaf by leaf, under `layout`'s names: the converter's targets, plus the
    tensors the loaders expect that our model never uses (SigLIP's post_layernorm: identity; image_newline:
    zeros); no lm_head.weight when tied."""
    out = []
    for t in targets(cfg):
        if tied and t.path == ("llm", "lm_head"):
            continue
        out += [PlannedTensor(from_llava_name(name, layout), t.source_shape, t, i)
                for i, name in enumerate(t.sources)]
    dv = cfg.vision.hidden_size
    unused = [(VISION_PREFIX + "post_layernorm.weight", (dv,), 1.0),
              (VISION_PREFIX + "post_layernorm.bias", (dv,), 0.0),
              ("model.image_newline", (cfg.llm.hidden_size,), 0.0)]
    return out + [PlannedTensor(from_llava_name(name, layout), shape, None, fill=fill)
                  for name, shape, fill in unused]


def assign_shards(tensors: list[PlannedTensor], itemsize: int, max_bytes: int) -> list[list[PlannedTensor]]:
    """Consecutive groups of at most max_bytes each (a bigger tensor gets a shard of its own), as
    transformers' save_pretrained splits."""
    shards: list[list[PlannedTensor]] = [[]]
    size = 0
    for t in tensors:
        nbytes = itemsize * int(np.prod(t.shape))
        if shards[-1] and size + nbytes > max_bytes:
            shards.append([])
            size = 0
        shards[-1].append(t)
        size += nbytes
    return shards


def shard_names(count: int) -> list[str]:
    return [SINGLE_FILE] if count == 1 else [f"model-{i + 1:05d}-of-{count:05d}.safetensors" for i in range(count)]


def write_safetensors(path: Path, tensors: list[PlannedTensor], dtype: str,
                      make: Callable[[PlannedTensor], np.ndarray]) -> None:
    """A safetensors file written tensor by tensor: the header (names, shapes, offsets) first, then each
    tensor's bytes as `make` returns it, so only one tensor is in memory."""
    itemsize = numpy_dtype(dtype).itemsize
    header: dict = {"__metadata__": {"format": "pt"}}
    offset = 0
    for t in tensors:
        size = itemsize * int(np.prod(t.shape))
        header[t.name] = {"dtype": SAFETENSORS_DTYPES[dtype], "shape": list(t.shape),
                          "data_offsets": [offset, offset + size]}
        offset += size
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the data starts 8-byte aligned
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)) + blob)
        for t in tensors:
            value = np.ascontiguousarray(make(t), numpy_dtype(dtype))
            if value.shape != t.shape:
                raise AssertionError(f"{t.name}: made shape {value.shape}, planned {t.shape}")
            f.write(memoryview(value.reshape(-1).view(np.uint8)))


def _token_ids(folder: Path) -> dict:
    """Special token ids for config.json, from the checkpoint's tokenizer (none without one)."""
    from streamvln_jax.text.tokenizer import IMAGE_TOKEN, load_tokenizer

    if not any((folder / name).is_file() for name in ("tokenizer.json", "vocab.json")):  # what load_tokenizer reads
        return {}
    tok = load_tokenizer(folder)
    ids = {"bos_token_id": tok.pad_token_id, "eos_token_id": tok.eos_token_id, "pad_token_id": tok.pad_token_id}
    image = tok.convert_tokens_to_ids(IMAGE_TOKEN)
    if image is not None and image != tok.unk_token_id:
        ids["image_token_id"] = image
    return ids


def _write_streamvln_config(folder: Path, cfg: ModelConfig, dtype: str, token_ids: dict, tied: bool) -> None:
    config = {**config_json(cfg, "llava", dtype, token_ids), "tie_word_embeddings": tied}
    v = cfg.vision
    if (v.hidden_size, v.patch_size, v.image_size, v.num_heads) == (1152, 14, 384, SO400M_HEADS):
        config["mm_vision_tower"] = SO400M_TOWER  # the official loader builds the tower from this name
    (folder / CONFIG_FILE).write_text(json.dumps(config, indent=2))


def _write_onevision_config(folder: Path, cfg: ModelConfig, dtype: str, token_ids: dict, tied: bool) -> None:
    """transformers' LlavaOnevisionConfig, saved by transformers; plus text_config.rope_theta, which
    transformers 4 reads (5 reads rope_parameters, and would leave a 4.x loader at Qwen2's default 10000)."""
    hf = onevision_config(cfg, token_ids)
    hf.architectures = ["LlavaOnevisionForConditionalGeneration"]
    hf.tie_word_embeddings = hf.text_config.tie_word_embeddings = tied
    hf.dtype = dtype
    hf.save_pretrained(folder)
    config = json.loads((folder / CONFIG_FILE).read_text())
    config["text_config"]["rope_theta"] = cfg.llm.rope_theta
    (folder / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")


CONFIG_WRITERS = {"streamvln": _write_streamvln_config, "onevision": _write_onevision_config}


def _is_tied(reader: ParamReader, rows: int = 8192) -> bool:
    """lm_head equals the transposed embedding bit for bit (a tied source, converted): written as
    tie_word_embeddings, as the source was. Compared in blocks of rows, never two whole copies."""
    vocab = reader.abstract["llm"]["embed"].shape[0]
    blocks = [np.s_[i:min(i + rows, vocab)] for i in range(0, vocab, rows)]  # TensorStore does not clip
    return all(np.array_equal(reader.read(("llm", "embed"), (block,)),
                              reader.read(("llm", "lm_head"), (slice(None), block)).T) for block in blocks)


def export(checkpoint: str | os.PathLike, dst: str | os.PathLike, layout: str, dtype: str | None = None,
           overwrite: bool = False, max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
           progress: bool = True) -> ExportReport:
    """Write checkpoint (a folder `load_pretrained` reads) into dst in `layout` (see the module docstring);
    dtype defaults to the checkpoint's param dtype."""
    from tqdm import tqdm

    from streamvln_jax.model.checkpoint import PARAMS_DIR, load_model_config
    from streamvln_jax.text.tokenizer import copy_tokenizer_files

    if layout not in EXPORT_LAYOUTS:
        raise UserError(f"--layout {layout!r}: expected one of {', '.join(EXPORT_LAYOUTS)}")
    if dtype is not None and dtype not in DTYPES:
        raise UserError(f"--dtype {dtype!r}: expected one of {', '.join(DTYPES)}")
    checkpoint, dst = Path(checkpoint), Path(dst)
    if not checkpoint.is_dir():
        raise UserError(f"{checkpoint}: checkpoint folder not found")
    cfg = load_model_config(checkpoint)
    params_dir = checkpoint.absolute() / PARAMS_DIR
    if not params_dir.is_dir():
        raise UserError(f"{checkpoint}: no {PARAMS_DIR}/ folder in the checkpoint")
    _check_destination(checkpoint, dst, overwrite)
    dtype = dtype or cfg.param_dtype
    reader = ParamReader(params_dir, cfg)
    tied = _is_tied(reader)
    tensors = plan_tensors(cfg, EXPORT_LAYOUTS[layout], tied)
    itemsize = numpy_dtype(dtype).itemsize
    shards = assign_shards(tensors, itemsize, max_shard_bytes)
    files = shard_names(len(shards))
    rounded = (cfg.param_dtype, dtype) == ("float32", "bfloat16")
    notes = [f"rounded from {cfg.param_dtype} to {dtype}"] if rounded else []
    token_ids = _token_ids(checkpoint)
    if not token_ids:
        notes.append("no tokenizer files in the checkpoint: none written, no token ids in config.json")

    bar = tqdm(total=len(tensors), desc="export", unit="tensor", disable=not progress)

    def make(t: PlannedTensor) -> np.ndarray:
        bar.update()
        if t.target is None:
            return np.full(t.shape, t.fill, np.float32)
        return t.target.to_torch(reader.read(t.target.path, t.layer if t.target.stacked else ()))

    tmp = make_temp_dir(dst)
    try:
        with bar:
            for file, group in zip(files, shards):
                write_safetensors(tmp / file, group, dtype, make)
        if len(files) > 1:
            index = {"metadata": {"total_size": sum(itemsize * int(np.prod(t.shape)) for t in tensors)},
                     "weight_map": {t.name: file for file, group in zip(files, shards) for t in group}}
            (tmp / INDEX_FILE).write_text(json.dumps(index, indent=2))
        CONFIG_WRITERS[layout](tmp, cfg, dtype, token_ids, tied)
        copied = copy_tokenizer_files(checkpoint, tmp)  # the checkpoint's generation_config.json, when it has one
        if token_ids and GENERATION_CONFIG not in copied:
            write_generation_config(tmp, token_ids)
        replace_dir(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportReport(config=cfg, layout=layout, dtype=dtype, files=files, num_tensors=len(tensors), tied=tied,
                        copied=copied, notes=notes)
