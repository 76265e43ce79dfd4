"""A PyTorch checkpoint folder: config.json + safetensors (one file, or shards with an index), read lazily.

`open_source(folder)` reads only the JSON files and the safetensors headers (names, shapes, dtypes);
`infer_model_config(source)` derives our ModelConfig from config.json and the tensor shapes.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

from streamvln_jax.config import LLMConfig, ModelConfig, VisionConfig, read_json_object
from streamvln_jax.convert.mapping import (
    VISION_PREFIX,
    closest_prefixes,
    detect_layout,
    from_llava_name,
    to_llava_name,
)
from streamvln_jax.errors import UserError

CONFIG_FILE = "config.json"
INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
SO400M_HEADS = 16  # SigLIP so400m; LLaVA configs carry no vision dims (docs/streamvln_facts.md, "Vision tower")
QWEN2_DEFAULT_ROPE_THETA = 10000.0  # transformers' Qwen2Config default, used when config.json has none


@dataclasses.dataclass(frozen=True)
class TensorInfo:
    file: Path
    name: str  # name in the source file
    shape: tuple[int, ...]
    dtype: str


@dataclasses.dataclass
class Source:
    folder: Path
    config: dict
    files: list[Path]
    layout: str
    tensors: dict[str, TensorInfo]  # keyed by LLaVA-layout name
    notes: list[str] = dataclasses.field(default_factory=list)

    def source_name(self, llava_name: str) -> str:
        return from_llava_name(llava_name, self.layout)

    def shape(self, llava_name: str) -> tuple[int, ...]:
        if llava_name not in self.tensors:
            raise UserError(f"{self.folder}: tensor {self.source_name(llava_name)} is missing")
        return self.tensors[llava_name].shape


def _safetensors_files(folder: Path) -> tuple[list[Path], dict | None]:
    """The safetensors files to read, and the index's weight_map (tensor name -> file name) if there is one."""
    index = folder / INDEX_FILE
    if index.exists():
        weight_map = read_json_object(index).get("weight_map")
        if not isinstance(weight_map, dict) or not weight_map:
            raise UserError(f"{index}: no 'weight_map' object")
        return [folder / name for name in dict.fromkeys(weight_map.values())], weight_map
    if (folder / SINGLE_FILE).exists():
        return [folder / SINGLE_FILE], None
    files = sorted(folder.glob("*.safetensors"))
    if not files:
        raise UserError(f"{folder}: no safetensors files (expected {SINGLE_FILE} or {INDEX_FILE})")
    return files, None


def _check_placement(info: TensorInfo, path: Path, weight_map: dict | None, earlier: TensorInfo | None) -> None:
    """Every tensor is in one file, and in the file the index names: otherwise which copy is meant is a guess."""
    if earlier is not None:
        raise UserError(f"{path}: tensor {info.name} is also in {earlier.file.name}; a tensor must be in one "
                        "shard only (which copy is meant?)")
    if weight_map is not None and weight_map.get(info.name) != path.name:
        listed = weight_map.get(info.name)
        where = f"lists it in {listed}" if listed else "does not list it"
        raise UserError(f"{path}: tensor {info.name} is in this shard but {INDEX_FILE} {where}")


def read_header(path: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    """{name: (shape, dtype)} of one safetensors file, without reading tensor data."""
    from safetensors import safe_open

    if not path.is_file():
        raise UserError(f"{path}: safetensors file not found")
    try:
        with safe_open(str(path), framework="np") as f:
            out = {}
            for name in f.keys():
                sl = f.get_slice(name)
                out[name] = (tuple(sl.get_shape()), str(sl.get_dtype()))
            return out
    except UserError:
        raise
    except Exception as e:  # safetensors raises its own error types for corrupt headers
        raise UserError(f"{path}: unreadable safetensors file ({type(e).__name__}: {e})") from None


def open_source(folder: str | Path) -> Source:
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: source checkpoint folder not found")
    config = read_json_object(folder / CONFIG_FILE)
    files, weight_map = _safetensors_files(folder)
    raw: dict[str, TensorInfo] = {}
    for path in files:
        for name, (shape, dtype) in read_header(path).items():
            info = TensorInfo(path, name, shape, dtype)
            _check_placement(info, path, weight_map, raw.get(name))
            raw[name] = info
    layout = detect_layout(raw)
    if layout is None:
        sample = ", ".join(sorted(raw)[:3])
        closest = ", ".join(closest_prefixes(raw))
        raise UserError(f"{folder}: unknown checkpoint layout (tensor names like {sample}); the closest known "
                        f"prefixes are {closest} (docs/convert.md lists the layouts)")
    tensors = {to_llava_name(name, layout): info for name, info in raw.items()}
    return Source(folder=folder, config=config, files=files, layout=layout, tensors=tensors)


# ---------------------------------------------------------------------------------------------------------
# config inference


def _count_layers(tensors: dict, pattern: str) -> int:
    regex = re.compile(pattern)
    found = {int(m.group(1)) for name in tensors if (m := regex.match(name))}
    return max(found) + 1 if found else 0


def _section(config: dict, key: str, where: str) -> dict:
    value = config.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise UserError(f"{where}: '{key}' must be an object, found {type(value).__name__}")
    return value


def _field(section: dict, key: str, kind: type, where: str, default=None):
    value = section.get(key, default)
    if value is None:
        return None
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise UserError(f"{where}: '{key}' must be an integer, found {value!r}")
    if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise UserError(f"{where}: '{key}' must be a number, found {value!r}")
    return kind(value)


def _rope_theta(text: dict, where: str, notes: list[str]) -> float:
    theta = _field(text, "rope_theta", float, where)
    params = text.get("rope_parameters")
    if theta is None and isinstance(params, dict):  # transformers 5 writes rope_parameters.rope_theta
        theta = _field(params, "rope_theta", float, where + " rope_parameters")
    if theta is None:
        notes.append(f"rope_theta not in {CONFIG_FILE}; using the Qwen2Config default {QWEN2_DEFAULT_ROPE_THETA}")
        theta = QWEN2_DEFAULT_ROPE_THETA
    scaling = text.get("rope_scaling")
    if scaling:
        # StreamVLN forces rope_scaling=None at init (docs/streamvln_facts.md, "Model data path").
        notes.append(f"rope_scaling {scaling} ignored (StreamVLN sets rope_scaling=None)")
    return theta


def _llm_config(src: Source, where: str) -> LLMConfig:
    # docs/streamvln_facts.md, "Checkpoint config fields": read the flat Qwen2 fields (LLaVA) or text_config
    # (LlavaOnevision); never key on model_type.
    text = _section(src.config, "text_config", where) or src.config
    if text.get("use_sliding_window"):
        raise UserError(f"{where}: use_sliding_window=true is not supported (Qwen2 sliding-window attention)")
    embed_rows, embed_width = src.shape("model.embed_tokens.weight")
    hidden = _field(text, "hidden_size", int, where, embed_width)
    heads = _field(text, "num_attention_heads", int, where)
    if heads is None:
        raise UserError(f"{where}: num_attention_heads is missing (the head count cannot be read from shapes)")
    head_dim = _field(text, "head_dim", int, where) or hidden // heads
    kv_rows = src.shape("model.layers.0.self_attn.k_proj.weight")[0]
    return LLMConfig(
        hidden_size=hidden,
        intermediate_size=_field(text, "intermediate_size", int, where,
                                 src.shape("model.layers.0.mlp.gate_proj.weight")[0]),
        num_layers=_field(text, "num_hidden_layers", int, where,
                          _count_layers(src.tensors, r"^model\.layers\.(\d+)\.")),
        num_heads=heads,
        num_kv_heads=_field(text, "num_key_value_heads", int, where, kv_rows // head_dim),
        head_dim=head_dim,
        vocab_size=_field(text, "vocab_size", int, where, embed_rows),
        rope_theta=_rope_theta(text, where, src.notes),
        rms_norm_eps=_field(text, "rms_norm_eps", float, where, 1e-6),
        max_position_embeddings=_field(text, "max_position_embeddings", int, where, 32768),
    )


def _vision_layers(src: Source, vision: dict, where: str) -> int:
    in_files = _count_layers(src.tensors, "^" + re.escape(VISION_PREFIX) + r"encoder\.layers\.(\d+)\.")
    if src.layout == "llava":
        # LLaVA deleted the last SigLIP layer before saving: every saved layer is used
        # (docs/streamvln_facts.md, "Vision tower").
        return in_files
    n = _field(vision, "num_hidden_layers", int, where, in_files)
    feature_layer = src.config.get("vision_feature_layer", -1)
    if not isinstance(feature_layer, int) or isinstance(feature_layer, bool):
        raise UserError(f"{where}: vision_feature_layer={feature_layer!r} is not supported (one integer layer only)")
    # hidden_states has n + 1 entries (embeddings, then each layer): index -1 is layer n's output.
    used = n + 1 + feature_layer if feature_layer < 0 else feature_layer
    if not 1 <= used <= n:
        raise UserError(f"{where}: vision_feature_layer={feature_layer} selects no encoder layer of {n}")
    strategy = src.config.get("vision_feature_select_strategy", "full")
    if strategy != "full":
        raise UserError(f"{where}: vision_feature_select_strategy={strategy!r} is not supported (StreamVLN keeps "
                        "all patches: 'full')")
    return used


def _image_size(src: Source, vision: dict, grid: int, patch: int, where: str) -> int:
    """The frame size the tower was trained at. SigLIP so400m is 384 px with 27 patches of 14 px (the last 6 px
    are never seen), so grid * patch (378) is not it: read vision_config.image_size, or the `-384` that ends
    a LLaVA config's mm_vision_tower name, and keep it when it gives the position embedding's grid."""
    size = _field(vision, "image_size", int, where)
    origin = "vision_config.image_size"
    tower = src.config.get("mm_vision_tower")
    if size is None and isinstance(tower, str) and (m := re.search(r"patch(\d+)-(\d+)$", tower)):
        size, origin = int(m.group(2)), f"mm_vision_tower {tower!r}"
    if size is not None and size // patch == grid:
        return size
    if size is not None:
        src.notes.append(f"{origin} says {size} px, but the position embedding has {grid}x{grid} patches of "
                         f"{patch} px: using {grid * patch} px")
    return grid * patch


def _vision_config(src: Source, where: str) -> VisionConfig:
    vision = _section(src.config, "vision_config", where)
    width, channels, patch, patch_w = src.shape(VISION_PREFIX + "embeddings.patch_embedding.weight")
    num_patches = src.shape(VISION_PREFIX + "embeddings.position_embedding.weight")[0]
    grid = math.isqrt(num_patches)
    if channels != 3 or patch != patch_w or grid * grid != num_patches:
        raise UserError(f"{src.folder}: vision embeddings of shape [{width},{channels},{patch},{patch_w}] with "
                        f"{num_patches} positions are not a square RGB patch grid")
    return VisionConfig(
        hidden_size=width,
        intermediate_size=src.shape(VISION_PREFIX + "encoder.layers.0.mlp.fc1.weight")[0],
        num_layers=_vision_layers(src, vision, where),
        num_heads=_field(vision, "num_attention_heads", int, where, SO400M_HEADS),
        patch_size=patch,
        image_size=_image_size(src, vision, grid, patch, where),
        layer_norm_eps=_field(vision, "layer_norm_eps", float, where, 1e-6),
    )


def _check_projector(src: Source, where: str) -> None:
    kind = src.config.get("mm_projector_type", "mlp2x_gelu")
    act = src.config.get("projector_hidden_act", "gelu")
    if kind != "mlp2x_gelu" or act != "gelu":
        raise UserError(f"{where}: projector {kind!r} with activation {act!r} is not supported (mlp2x_gelu only)")


def infer_model_config(src: Source, dtype: str = "bfloat16") -> ModelConfig:
    where = str(src.folder / CONFIG_FILE)
    _check_projector(src, where)
    cfg = ModelConfig(vision=_vision_config(src, where), llm=_llm_config(src, where), dtype=dtype, param_dtype=dtype)
    if cfg.vision.hidden_size % cfg.vision.num_heads:
        raise UserError(f"{where}: vision width {cfg.vision.hidden_size} is not divisible by "
                        f"vision_config.num_attention_heads={cfg.vision.num_heads}")
    return cfg
