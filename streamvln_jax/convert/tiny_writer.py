"""Random PyTorch-layout checkpoints (the `make-tiny` command's implementation).

The tensors are those `mapping.targets` needs (torch shapes) plus the ones real checkpoints carry and the
converter ignores: SigLIP's post_layernorm and image_newline. Each tensor's values depend only on the seed and
its LLaVA-layout name. The layouts the installed transformers writes (`hf5`: save_pretrained, `hf5_state_dict`:
safetensors.torch.save_file of model.state_dict()) are written by transformers itself from a
LlavaOnevisionForConditionalGeneration holding those values; the others (`llava`, and `hf_legacy` /
`hf4_state_dict`, which only transformers 4 writes) with numpy + safetensors under the layout's names, the
LlavaOnevision ones with the HF converter's padded vocabulary.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np

from streamvln_jax.config import LLMConfig, ModelConfig, VisionConfig, load_config
from streamvln_jax.convert.mapping import LAYOUTS, VISION_PREFIX, from_llava_name, targets
from streamvln_jax.convert.source import CONFIG_FILE, INDEX_FILE, SINGLE_FILE, SO400M_HEADS
from streamvln_jax.errors import UserError

TINY_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
# Qwen2-0.5B's LLM (hidden 896, 24 layers, 14 heads, 2 kv heads) with a small 384 px SigLIP.
MID = ModelConfig(
    vision=VisionConfig(hidden_size=384, intermediate_size=1536, num_layers=6, num_heads=6, patch_size=14,
                        image_size=384),
    llm=LLMConfig(hidden_size=896, intermediate_size=4864, num_layers=24, num_heads=14, num_kv_heads=2, head_dim=64,
                  vocab_size=151936, rope_theta=1_000_000.0, rms_norm_eps=1e-6, max_position_embeddings=32768),
    dtype="float32", param_dtype="float32")
VOCAB_TOKENS_PADDED = ("model.embed_tokens.weight", "lm_head.weight")
TRANSFORMERS_LAYOUTS = ("hf5", "hf5_state_dict")  # written by the installed transformers (5.x)
PADDED_LAYOUTS = ("hf_legacy", "hf4_state_dict")  # written here under transformers 4's names, vocab padded
SAMPLE_TEXTS = (  # the tiny tokenizer's training text (plus the dialogue's fixed strings)
    "Walk forward past the sofa, turn left at the kitchen and stop next to the fridge.",
    "Go up the stairs, then turn right and wait by the open door of the bedroom.",
    "Exit the bathroom, walk down the hallway and stop in front of the painting.",
)


def model_config_for(size: str) -> ModelConfig:
    if size == "mid":
        return MID
    if size == "tiny":
        if not TINY_CONFIG.is_file():
            raise UserError(f"{TINY_CONFIG}: not found (make-tiny reads the tiny size from it)")
        return load_config(TINY_CONFIG).model
    raise UserError(f"--size {size!r}: expected tiny or mid")


def padded_vocab(vocab: int) -> int:
    """The HF LlavaOnevision converter's vocabulary: vocab + 2 rounded up to a multiple of 64
    (docs/streamvln_facts.md, "Checkpoint layouts")."""
    return -(-(vocab + 2) // 64) * 64


def llava_tensor_shapes(cfg: ModelConfig, layout: str) -> dict[str, tuple[int, ...]]:
    """LLaVA-layout name -> torch shape of every tensor the checkpoint holds."""
    shapes = {}
    for t in targets(cfg):
        for name in t.sources:
            shapes[name] = t.source_shape
    dv = cfg.vision.hidden_size
    shapes[VISION_PREFIX + "post_layernorm.weight"] = (dv,)
    shapes[VISION_PREFIX + "post_layernorm.bias"] = (dv,)
    shapes["model.image_newline"] = (cfg.llm.hidden_size,)
    if layout in PADDED_LAYOUTS:
        for name in VOCAB_TOKENS_PADDED:
            shapes[name] = (padded_vocab(cfg.llm.vocab_size), cfg.llm.hidden_size)
    return shapes


def random_tensor(name: str, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Like the parity reference: N(0, 0.02) matrices, norms 1 + N(0, 0.1), biases N(0, 0.1)."""
    if len(shape) == 1 and ("norm" in name or name.endswith("layer_norm1.weight") or name.endswith("layer_norm2.weight")):
        return (1.0 + 0.1 * rng.standard_normal(shape, np.float32)).astype(np.float32)
    if name.endswith("bias") or len(shape) == 1:
        return (0.1 * rng.standard_normal(shape, np.float32)).astype(np.float32)
    return (0.02 * rng.standard_normal(shape, np.float32)).astype(np.float32)


def _qwen2_fields(c: LLMConfig, layout: str) -> dict:
    fields = {
        "hidden_size": c.hidden_size, "intermediate_size": c.intermediate_size, "num_hidden_layers": c.num_layers,
        "num_attention_heads": c.num_heads, "num_key_value_heads": c.num_kv_heads, "head_dim": c.head_dim,
        "vocab_size": c.vocab_size, "rms_norm_eps": c.rms_norm_eps, "hidden_act": "silu",
        "max_position_embeddings": c.max_position_embeddings, "tie_word_embeddings": False,
        "use_sliding_window": False,
    }
    if layout in TRANSFORMERS_LAYOUTS:  # transformers 5 style
        fields["rope_parameters"] = {"rope_type": "default", "rope_theta": c.rope_theta}
    else:
        fields["rope_theta"] = c.rope_theta
    return fields


def config_json(cfg: ModelConfig, layout: str, dtype: str, token_ids: dict) -> dict:
    """config.json as each layout's writer saves it
    (docs/streamvln_facts.md, "Checkpoint config fields"; LLaVA has no vision dims)."""
    v = cfg.vision
    if layout == "llava":
        out = {"architectures": ["StreamVLNForCausalLM"], "model_type": "qwen2", **_qwen2_fields(cfg.llm, layout),
               "mm_vision_tower": f"random/siglip-patch{v.patch_size}-{v.image_size}", "mm_hidden_size": v.hidden_size,
               "mm_projector_type": "mlp2x_gelu", "mm_vision_select_layer": -2, "mm_vision_select_feature": "patch",
               "mm_patch_merge_type": "flat", "mm_spatial_pool_mode": "bilinear", "mm_spatial_pool_stride": None,
               "mm_newline_position": "grid", "mm_use_im_start_end": False, "mm_use_im_patch_token": False,
               "torch_dtype": dtype, **token_ids}
        if v.num_heads != SO400M_HEADS:  # the only way a LLaVA config can state a non-so400m head count
            out["vision_config"] = {"num_attention_heads": v.num_heads}
        return out
    return {
        "architectures": ["LlavaOnevisionForConditionalGeneration"], "model_type": "llava_onevision",
        "text_config": {"model_type": "qwen2", **_qwen2_fields(cfg.llm, layout), **token_ids},
        "vision_config": {"model_type": "siglip_vision_model", "hidden_size": v.hidden_size,
                          "intermediate_size": v.intermediate_size, "num_hidden_layers": v.num_layers,
                          "num_attention_heads": v.num_heads, "patch_size": v.patch_size,
                          "image_size": v.image_size, "layer_norm_eps": v.layer_norm_eps, "vision_use_head": False},
        "vision_feature_layer": -1, "vision_feature_select_strategy": "full", "projector_hidden_act": "gelu",
        "image_token_index": token_ids.get("image_token_id", 0), "tie_word_embeddings": False,
        "torch_dtype": dtype,
    }


def _shard_names(count: int) -> list[str]:
    if count == 1:
        return [SINGLE_FILE]
    return [f"model-{i + 1:05d}-of-{count:05d}.safetensors" for i in range(count)]


def _assign_shards(shapes: dict[str, tuple[int, ...]], count: int) -> list[list[str]]:
    """Split names (in order) into `count` groups of about equal element counts."""
    sizes = {n: int(np.prod(s)) for n, s in shapes.items()}
    budget = sum(sizes.values()) / count
    groups: list[list[str]] = [[] for _ in range(count)]
    total = 0
    for name, size in sizes.items():
        groups[min(int(total // budget), count - 1)].append(name)
        total += size
    return [g for g in groups if g]


def write_tokenizer(dst: Path, vocab_size: int) -> dict:
    """Tiny Qwen2-style tokenizer in dst; returns the special token ids for config.json."""
    from streamvln_jax.text.tokenizer import IMAGE_TOKEN, build_tiny_tokenizer

    tok = build_tiny_tokenizer(SAMPLE_TEXTS, vocab_size=min(vocab_size, 1024), out_dir=dst)
    ids = {"bos_token_id": tok.pad_token_id, "eos_token_id": tok.eos_token_id, "pad_token_id": tok.pad_token_id,
           "image_token_id": tok.convert_tokens_to_ids(IMAGE_TOKEN)}
    write_generation_config(dst, ids)
    return ids


def write_generation_config(dst: Path, token_ids: dict) -> None:
    """generation_config.json: greedy decoding, the tokenizer's eos and pad."""
    generation = {"eos_token_id": token_ids["eos_token_id"], "pad_token_id": token_ids["pad_token_id"],
                  "do_sample": False}
    (dst / "generation_config.json").write_text(json.dumps(generation, indent=2))


def write_weights(dst: Path, shapes: dict[str, tuple[int, ...]], layout: str, seed: int, dtype: str,
                  shards: int) -> list[str]:
    """Random tensors under their `layout` names, one shard in memory at a time. Returns the file names."""
    from safetensors.numpy import save_file

    from streamvln_jax.convert.converter import numpy_dtype

    np_dtype = numpy_dtype(dtype)
    order = {name: i for i, name in enumerate(shapes)}
    groups = _assign_shards(shapes, shards)
    files = _shard_names(len(groups))
    weight_map, total_bytes = {}, 0
    for file, names in zip(files, groups):
        tensors = {}
        for name in names:
            rng = np.random.default_rng([seed, order[name]])  # independent of sharding
            theirs = from_llava_name(name, layout)
            tensors[theirs] = random_tensor(name, shapes[name], rng).astype(np_dtype)
            weight_map[theirs] = file
            total_bytes += tensors[theirs].nbytes
        save_file(tensors, str(dst / file), metadata={"format": "pt"})
        del tensors
    if len(files) > 1:
        index = {"metadata": {"total_size": total_bytes}, "weight_map": weight_map}
        (dst / INDEX_FILE).write_text(json.dumps(index, indent=2))
    return files


def onevision_config(cfg: ModelConfig, token_ids: dict):
    """transformers' LlavaOnevisionConfig of `cfg`: all SigLIP layers used, every patch kept (StreamVLN's tower)."""
    from transformers import LlavaOnevisionConfig

    v = cfg.vision
    vision = {"model_type": "siglip_vision_model", "hidden_size": v.hidden_size,
              "intermediate_size": v.intermediate_size, "num_hidden_layers": v.num_layers,
              "num_attention_heads": v.num_heads, "patch_size": v.patch_size, "image_size": v.image_size,
              "layer_norm_eps": v.layer_norm_eps, "vision_use_head": False}
    text = {"model_type": "qwen2", **_qwen2_fields(cfg.llm, "hf5"), **token_ids}
    text.pop("image_token_id", None)
    return LlavaOnevisionConfig(vision_config=vision, text_config=text, vision_feature_layer=-1,
                                vision_feature_select_strategy="full", tie_word_embeddings=False,
                                image_token_index=token_ids.get("image_token_id", 0))


def transformers_model(cfg: ModelConfig, tensors: dict, token_ids: dict, dtype: str):
    """A LlavaOnevisionForConditionalGeneration holding `tensors` (LLaVA-layout names, every one needed)."""
    import torch
    from transformers import LlavaOnevisionForConditionalGeneration

    with torch.device("meta"):  # no random init: every weight is assigned below
        model = LlavaOnevisionForConditionalGeneration(onevision_config(cfg, token_ids))
    torch_dtype = getattr(torch, dtype)
    state = {from_llava_name(k, "hf5_state_dict"): torch.from_numpy(np.asarray(t, np.float32)).to(torch_dtype)
             for k, t in tensors.items()}
    model.load_state_dict(state, strict=True, assign=True)
    return model.eval()


def write_with_transformers(dst: Path, cfg: ModelConfig, layout: str, seed: int, dtype: str, shards: int,
                            token_ids: dict) -> None:
    """`hf5`: model.save_pretrained(dst); `hf5_state_dict`: safetensors.torch.save_file(model.state_dict()) in
    `shards` files (+ index) and model.config.save_pretrained(dst)."""
    from safetensors.torch import save_file

    shapes = llava_tensor_shapes(cfg, layout)
    tensors = {name: random_tensor(name, shape, np.random.default_rng([seed, i]))
               for i, (name, shape) in enumerate(shapes.items())}
    model = transformers_model(cfg, tensors, token_ids, dtype)
    del tensors
    if layout == "hf5":
        total = sum(t.numel() * t.element_size() for t in model.state_dict().values())
        model.save_pretrained(dst, max_shard_size=total // shards + 1 if shards > 1 else total + 1)
        return
    state = model.state_dict()
    groups = _assign_shards({k: tuple(t.shape) for k, t in state.items()}, shards)
    files = _shard_names(len(groups))
    for file, names in zip(files, groups):
        save_file({k: state[k].contiguous() for k in names}, str(dst / file), metadata={"format": "pt"})
    if len(files) > 1:
        weight_map = {k: file for file, names in zip(files, groups) for k in names}
        total = sum(t.numel() * t.element_size() for t in state.values())
        (dst / INDEX_FILE).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                                 indent=2))
    model.config.save_pretrained(dst)


def write_tiny_torch_checkpoint(dst, layout: str = "llava", size: str = "tiny", seed: int = 0,
                                dtype: str = "float32", shards: int = 1, overwrite: bool = False,
                                tokenizer: bool = True) -> ModelConfig:
    """Write a random checkpoint folder in a PyTorch (safetensors) layout at dst (atomically); returns its model
    config. `streamvln_jax.testing.write_tiny_checkpoint` writes our own (orbax) checkpoint folder instead."""
    from streamvln_jax.convert.converter import make_temp_dir, replace_dir

    if layout not in LAYOUTS:
        raise UserError(f"--layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
    if shards < 1:
        raise UserError(f"--shards {shards}: must be >= 1")
    dst = Path(dst)
    if dst.exists() and not overwrite:
        raise UserError(f"{dst}: already exists (pass --overwrite to replace it)")
    if not dst.parent.is_dir():
        raise UserError(f"{dst.parent}: destination parent folder not found")
    cfg = dataclasses.replace(model_config_for(size), dtype=dtype, param_dtype=dtype)
    tmp = make_temp_dir(dst)
    try:
        token_ids = write_tokenizer(tmp, cfg.llm.vocab_size) if tokenizer else {}
        if layout in TRANSFORMERS_LAYOUTS:
            write_with_transformers(tmp, cfg, layout, seed, dtype, shards, token_ids)
        else:
            write_weights(tmp, llava_tensor_shapes(cfg, layout), layout, seed, dtype, shards)
            (tmp / CONFIG_FILE).write_text(json.dumps(config_json(cfg, layout, dtype, token_ids), indent=2))
        replace_dir(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return cfg
