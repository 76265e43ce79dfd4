"""Typed, frozen (hashable) configs, loaded from YAML with `key=value` overrides.

Every section is a frozen dataclass so a config can be a static argument of `jax.jit`.
`load_config("configs/tiny.yaml", ["train.learning_rate=1e-4"])` returns a `Config`.
Unknown keys and values of the wrong type raise `ConfigError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Any, Sequence

from streamvln_jax.errors import UserError, comma_list
from streamvln_jax.vlnce.files import atomic_write


class ConfigError(UserError, ValueError):
    """A config file or override is malformed; the message names the file and key."""


# The allowed values of the enum-like keys, checked when a config loads (`from_dict`); the modules that use a
# value take its tuple from here.
DEFAULT_CONFIG_FILE = os.path.join("configs", "tiny.yaml")  # what eval and collect load without --config
DTYPES = ("bfloat16", "float16", "float32")
REMAT_POLICIES = ("none", "full", "dots")  # model.layers.remat_policy
PROMPT_STYLES = ("train", "official_eval")  # the keys of the dialogue's MEMORY_PHRASES
PRUNING_MODES = ("none", "memory", "all")
DEPTH_REDUCTIONS = ("center", "median", "mean")  # agent.pruning
TUNABLE_PARTS = ("mm_vision_tower", "mm_mlp_adapter", "mm_language_model")  # train.optimizer


def choice(default: Any, choices: tuple) -> Any:
    """A field whose value (or, for a tuple field, each element) must be one of `choices`."""
    return field(default=default, metadata={"choices": choices})


@dataclass(frozen=True)
class VisionConfig:
    # SigLIP so400m as LLaVA-Video builds it
    # (docs/streamvln_facts.md, "Vision tower"): 27 layers, the last deleted -> 26.
    hidden_size: int = 1152
    intermediate_size: int = 4304
    num_layers: int = 26
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = 384
    layer_norm_eps: float = 1e-6

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads


@dataclass(frozen=True)
class LLMConfig:
    # Qwen2-7B (docs/streamvln_facts.md, "Qwen2 language model").
    hidden_size: int = 3584
    intermediate_size: int = 18944
    num_layers: int = 28
    num_heads: int = 28
    num_kv_heads: int = 4
    head_dim: int = 128
    vocab_size: int = 152064
    rope_theta: float = 1_000_000.0
    rms_norm_eps: float = 1e-6
    max_position_embeddings: int = 32768


@dataclass(frozen=True)
class ModelConfig:
    vision: VisionConfig = field(default_factory=VisionConfig)
    llm: LLMConfig = field(default_factory=LLMConfig)
    # 2x2 bilinear pooling after the projector; the stride is hard-coded to 2 upstream
    # (docs/streamvln_facts.md, "Projector and pooling").
    pool_stride: int = 2
    dtype: str = choice("bfloat16", DTYPES)  # activations
    param_dtype: str = choice("bfloat16", DTYPES)  # weights as stored and used at inference
    remat: str = choice("none", REMAT_POLICIES)  # rematerialisation policy of the layer scan (training)

    @property
    def pooled_grid(self) -> int:
        return math.ceil(self.vision.grid / self.pool_stride)

    @property
    def tokens_per_frame(self) -> int:
        return self.pooled_grid**2


@dataclass(frozen=True)
class AgentConfig:
    # StreamVLN streaming (docs/streamvln_facts.md, "The paper in brief", "Streaming inference"):
    # 8 turns x 4 actions a window, 8 memory frames.
    window_turns: int = 8
    actions_per_turn: int = 4
    memory_frames: int = 8
    cache_capacity: int = 4096
    frame_store_capacity: int = 128  # stored frames per row; halved uniformly when full
    prompt_style: str = choice("train", PROMPT_STYLES)  # docs/streamvln_facts.md, "Quirks of the official code"
    # 1.05 reproduces the released generation_config (docs/streamvln_facts.md, "Decoding")
    repetition_penalty: float = 1.0
    # the instruction's share of a window start; real R2R val_seen needs at most 112 (tests/test_text_qwen2.py)
    max_instruction_tokens: int = 256
    seed: int = 0
    pruning: str = choice("none", PRUNING_MODES)  # docs/streamvln_facts.md, "Voxel pruning"
    # 0.15 m, stride 16: 26.5% of memory / 30.3% of visual tokens pruned on GridWorld-CE (paper: 28% / 32%),
    # tools/bench_pruning.py; docs/pruning.md
    voxel_size: float = 0.15
    prune_stride: int = 16
    prune_threshold: float = 0.1
    depth_reduce: str = choice("center", DEPTH_REDUCTIONS)
    # the depth sensor's range (sim.min_depth / sim.max_depth of the frames the agent sees): a reading at either
    # end is the sensor's clip value, no surface to prune by (docs/streamvln_facts.md, "Depth sensor")
    min_depth: float = 0.0
    max_depth: float = 10.0
    # The window-start prefill runs at the shortest of this many fixed chunk lengths that holds its kept tokens
    # (pruned and absent memory tokens compacted away); 1 = always the full length. docs/pruning.md
    prefill_buckets: int = 4
    # Attention over the cache runs over the shortest of 1/n, 2/n, ..., n/n of agent.cache_capacity that holds
    # every row's filled slots (n = slot_buckets; 1 = always the whole cache): a turn early in a window does not
    # attend over the empty rest. Each bucket is a branch XLA compiles (docs/benchmarks_agent.md).
    slot_buckets: int = 4
    # Window-start lanes (agent/lanes.py): at most max(start_lanes) rows prefill a window start per turn, into a
    # small fresh cache inserted into their rows, at the smallest of these counts that holds the turn's starters;
    # the other starters wait a turn. () = every starter at once over the whole batch (agent_step as is).
    start_lanes: tuple[int, ...] = ()
    # With start_lanes empty, eval's refill rollout and the policy server use lanes 1, 2, 4, ... up to
    # max(4, batch / 4) (agent.lanes.default_lanes); false: no lanes unless start_lanes is set.
    auto_lanes: bool = True
    # Later window starts keep the row's system + instruction KV (the same tokens at the same positions in every
    # window of an episode) and prefill only what follows (agent/turn.py, window_start); exact.
    reuse_instruction_prefix: bool = True


FRAME_DECODERS = ("pil", "ffmpeg")  # data.frame_decoder


@dataclass(frozen=True)
class DataConfig:
    folders: tuple[str, ...] = ()
    num_frames: int = 32  # window length in steps (docs/streamvln_facts.md, "Training windows")
    augment: bool = False
    # how a navigation JPEG becomes a model-size frame (data/pipeline.WindowBuilder.frame; docs/training.md,
    # "Input throughput per source"): pil = PIL decode + bicubic resize, the agent's own preprocessing;
    # ffmpeg = FFmpeg's decoder scaled from YUV in one pass (data/video.decode_image)
    frame_decoder: str = choice("pil", FRAME_DECODERS)
    # docs/streamvln_facts.md, "Dialogue template and labels", "Quirks of the official code"
    unmask_special_in_user: bool = True
    length_buckets: tuple[int, ...] = (1024, 2048, 4096)
    num_workers: int = 0
    seed: int = 42
    max_frames_per_sample: int = 16  # memory (8) + turns (8)
    # A curriculum of goal distances (data/mixture.CurriculumOrder): over the first curriculum_steps optimizer
    # steps the windows are drawn from the shortest trajectories only, the shortest curriculum_start share of
    # the windows at step 0 growing linearly to all of them; 0 turns it off (the official order).
    curriculum_steps: int = 0
    curriculum_start: float = 0.25

    def __post_init__(self):
        if self.curriculum_steps < 0:
            raise ConfigError(f"data.curriculum_steps ({self.curriculum_steps}): must be >= 0")
        if not 0.0 < self.curriculum_start <= 1.0:
            raise ConfigError(f"data.curriculum_start ({self.curriculum_start}): must be in (0, 1]")


MIXTURE_KINDS = ("trajectories", "llava_video", "scanqa", "mmc4")  # data/sources.py
MIXTURE_ORDERS = ("proportional", "task_grouped")  # data/mixture.py


@dataclass(frozen=True)
class AnnotationConfig:
    """One annotation file (or folder) of a mixture source and which of its items to use (data/selection.py)."""

    path: str = ""
    selection: str = "all"  # all, first:N, end:N, random:N (N a count or P%)
    subset: tuple[str, ...] = ()  # keep items whose video path contains one of these keywords


@dataclass(frozen=True)
class SourceConfig:
    name: str = ""
    kind: str = choice("trajectories", MIXTURE_KINDS)
    media: str = ""  # root of the videos / scene frames / images (unused for trajectories)
    annotations: tuple[AnnotationConfig, ...] = ()
    weight: float = 0.0  # proportional order: relative weight; 0 = the source's size
    num_frames: int = 32  # llava_video and scanqa: frames per sample (docs/streamvln_facts.md, "Co-training data")
    length_buckets: tuple[int, ...] = ()  # extra token buckets for this source's samples


@dataclass(frozen=True)
class MixtureConfig:
    """Co-training sources (docs/training.md, "Co-training"); empty: navigation windows of data.folders only."""

    sources: tuple[SourceConfig, ...] = ()
    # proportional: grain's weighted mixing, rows of a step from any source; task_grouped: every optimizer step
    # from one source, as the official run (docs/streamvln_facts.md, "Co-training data")
    order: str = choice("proportional", MIXTURE_ORDERS)


@dataclass(frozen=True)
class MeshConfig:
    data: int = 1
    fsdp: int = -1  # -1: all remaining devices
    tensor: int = 1


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 0  # 0: one epoch
    batch_size: int = 128  # global, in windows
    grad_accum: int = 1
    learning_rate: float = 2e-5
    vision_learning_rate: float = 5e-6
    projector_learning_rate: float = 2e-5
    min_learning_rate: float = 1.85e-5
    warmup_ratio: float = 0.075
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    # CE weight of the STOP action token against 1 for every other supervised token (the loss is the weighted
    # mean). STOP is one action per trajectory; 1.0 is the official objective.
    stop_loss_weight: float = 1.0
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    tunable_parts: tuple[str, ...] = choice(TUNABLE_PARTS, TUNABLE_PARTS)
    master_dtype: str = choice("float32", DTYPES)
    seed: int = 42
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    log_every: int = 10
    init_checkpoint: str = ""  # a converted checkpoint (params only)
    out_dir: str = "runs/train"


@dataclass(frozen=True)
class SimConfig:
    height: int = 384
    width: int = 384
    hfov: float = 79.0
    squash_from: tuple[int, int] = (480, 640)  # intrinsics of a 640x480 sensor squashed to (height, width)
    forward_step: float = 0.25
    turn_angle: float = 15.0
    max_steps: int = 500
    success_distance: float = 3.0
    allow_sliding: bool = True
    camera_height: float = 1.25
    # the navigable floor is the free floor eroded by this radius, computed when a scene is loaded
    # (docs/streamvln_facts.md, "Habitat settings": agentRadius)
    agent_radius: float = 0.1
    # depth is clipped to [min_depth, max_depth] and observed as (d - min) / (max - min)
    # (docs/streamvln_facts.md, "Depth sensor")
    min_depth: float = 0.0
    max_depth: float = 10.0
    render: bool = True

    def __post_init__(self):
        if not 0.0 <= self.min_depth < self.max_depth:
            raise ConfigError(f"sim.min_depth ({self.min_depth}) and sim.max_depth ({self.max_depth}): need "
                              "0 <= min_depth < max_depth")
        if self.agent_radius < 0.0:
            raise ConfigError(f"sim.agent_radius ({self.agent_radius}): must be >= 0")


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    data: DataConfig = field(default_factory=DataConfig)
    mixture: MixtureConfig = field(default_factory=MixtureConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    sim: SimConfig = field(default_factory=SimConfig)


# ----------------------------------------------------------------------------------------------
# dict <-> dataclass


def _coerce(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, found {type(value).__name__}")
        return from_dict(typ, value, where)
    if origin is tuple:
        if isinstance(value, str):
            value = comma_list(value) or []
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, found {value!r}")
        args = typing.get_args(typ)
        elem = args[0] if args else Any
        if len(args) == 2 and args[1] is Ellipsis or len(args) == 1:
            return tuple(_coerce(v, elem, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, found {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, found {value!r}")
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ConfigError(f"{where}: expected an integer, found {value!r}")
        try:
            return int(value)
        except ValueError:
            raise ConfigError(f"{where}: expected an integer, found {value!r}") from None
    if typ is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, found {value!r}") from None
    if typ is str:
        if not isinstance(value, (str, int, float)):
            raise ConfigError(f"{where}: expected a string, found {value!r}")
        return str(value)
    return value


def from_dict(cls: type, data: dict, where: str = "config") -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known keys are {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    for f in dataclasses.fields(cls):
        if f.name in kwargs and "choices" in f.metadata:
            _check_choice(kwargs[f.name], f.metadata["choices"], f"{where}.{f.name}")
    return cls(**kwargs)


def _check_choice(value: Any, choices: tuple, where: str) -> None:
    for v in value if isinstance(value, tuple) else (value,):
        if v not in choices:
            raise ConfigError(f"{where}: {v!r} is not one of {', '.join(choices)}")


def to_dict(cfg: Any) -> dict:
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            v = to_dict(v)
        elif isinstance(v, tuple):
            v = [to_dict(e) if dataclasses.is_dataclass(e) else e for e in v]
        out[f.name] = v
    return out


def _set_dotted(tree: dict, dotted: str, value: Any, where: str) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{where}: '{k}' in '{dotted}' is not a section")
    node[keys[-1]] = value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected key=value, e.g. train.learning_rate=1e-4")
        import yaml

        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw else ""
        _set_dotted(data, key.strip(), value, f"override '{item}'")
    return data


def load_config(path: str | os.PathLike | None = None, overrides: Sequence[str] = ()) -> Config:
    """Load a YAML config (or the defaults when path is None) and apply `key=value` overrides."""
    import yaml

    data: dict = {}
    where = "config"
    if path is not None:
        where = str(path)
        try:
            with open(path) as f:
                data = yaml.safe_load(f) or {}
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {path}") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping")
    data = apply_overrides(data, overrides)
    return from_dict(Config, data, where)


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    import yaml

    with atomic_write(os.fspath(path)) as f:
        yaml.safe_dump(to_dict(cfg), f, sort_keys=False, allow_unicode=True)


def model_config_from_dict(data: dict, where: str = "model config") -> ModelConfig:
    return from_dict(ModelConfig, data, where)


def read_json_object(path: str | os.PathLike) -> dict:
    """A JSON file whose top level is an object (checkpoint and tokenizer configs); a UserError naming the file
    when it is missing, unreadable, not JSON or not an object."""
    import json

    from streamvln_jax.errors import UserError

    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise UserError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: unreadable ({e})") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object at the top level")
    return data
