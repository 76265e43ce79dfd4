"""export: the inverse of convert, checked by the target's own loader (transformers, installed version) and by
round trips through our converter.

* onevision: `LlavaOnevisionForConditionalGeneration.from_pretrained(DST)` loads every tensor (none missing or
  unexpected) and gives our features and logits (relative error <= 1e-4, float32), and the same greedy actions
  as our StreamingAgent on an episode's turns.
* streamvln: the tensor names and config keys are those docs/streamvln_facts.md ("Checkpoint layouts",
  "Checkpoint config fields") lists for the LLaVA / StreamVLN release; no official loader runs here.
* convert(export(x)) == x bit for bit (both layouts; float32, bfloat16, bfloat16 widened to float32, tied head);
  export(convert(y)) == y's tensors bit for bit for checkpoints transformers wrote (tests/data 4.57.1 fixture,
  the installed version's save_pretrained).
"""

import dataclasses
import json
import re
from pathlib import Path

import jax
import ml_dtypes
import numpy as np
import pytest
import torch
import transformers
from safetensors import safe_open
from transformers import LlavaOnevisionForConditionalGeneration

from streamvln_jax import model as M
from streamvln_jax.cli import main as cli_main
from streamvln_jax.convert.converter import convert
from streamvln_jax.convert.export import export
from streamvln_jax.convert.mapping import VISION_PREFIX, to_llava_name
from streamvln_jax.convert.reference import rel_err
from streamvln_jax.convert.source import open_source
from streamvln_jax.convert.tiny_writer import write_tiny_torch_checkpoint
from streamvln_jax.errors import UserError
from streamvln_jax.model.params import host_init_params
from streamvln_jax.testing import ONE_LAYER, tiny_config, write_tiny_checkpoint
from streamvln_jax.text.tokenizer import copy_tokenizer_files

TOL = 1e-4
encode = jax.jit(M.encode_frames, static_argnums=0)
logits_fn = jax.jit(M.lm_logits, static_argnums=0)
TURNS = 4  # inside the first window (8 turns)
DATA = Path(__file__).resolve().parent / "data"
CFG = tiny_config(*ONE_LAYER)


def tensors(folder: Path) -> dict[str, np.ndarray]:
    """Every tensor of a safetensors checkpoint folder, by its name there."""
    out = {}
    for file in sorted(folder.glob("*.safetensors")):
        with safe_open(str(file), framework="np") as f:
            out.update({k: f.get_tensor(k) for k in f.keys()})
    return out


def same_params(a: dict, b: dict) -> bool:
    """Same tree, dtypes and bits."""
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        x.dtype == y.dtype and np.array_equal(np.asarray(x).view(np.uint8), np.asarray(y).view(np.uint8))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def ckpt_f32(root):
    """A tiny float32 checkpoint whose greedy actions are never STOP (eval tests' kind)."""
    return Path(write_tiny_checkpoint(str(root / "f32"), CFG.model, never_stop=True))


@pytest.fixture(scope="module")
def ckpt_bf16_tied(root, ckpt_f32):
    """bfloat16 params with lm_head equal to the transposed embedding (a tied source, converted)."""
    cfg = dataclasses.replace(CFG.model, param_dtype="bfloat16")
    params = jax.tree.map(lambda x: x.astype(ml_dtypes.bfloat16), host_init_params(cfg, 5, "float32", 0.1))
    params["llm"]["lm_head"] = np.ascontiguousarray(params["llm"]["embed"].T)
    M.save_pretrained(root / "bf16", cfg, params)
    copy_tokenizer_files(ckpt_f32, root / "bf16")
    return root / "bf16"


@pytest.fixture(scope="module")
def onevision(root, ckpt_f32):
    dst = root / "onevision"
    assert cli_main(["export", str(ckpt_f32), str(dst), "--layout", "onevision", "--no-progress"]) == 0
    model, info = LlavaOnevisionForConditionalGeneration.from_pretrained(dst, dtype=torch.float32,
                                                                         output_loading_info=True)
    return dst, model.eval(), info


def test_onevision_export_loads_in_transformers_with_our_logits(onevision, ckpt_f32):
    dst, ref, info = onevision
    assert transformers.__version__ == "5.27.1"  # the loader this test ran (docs/convert.md)
    assert not any(info.values()), info  # no missing, unexpected or mismatched tensors
    cfg, params = M.load_pretrained(ckpt_f32)
    d, tpf = cfg.llm.hidden_size, cfg.tokens_per_frame
    rng = np.random.default_rng(0)
    pixels = rng.uniform(-1, 1, (2, cfg.vision.image_size, cfg.vision.image_size, 3)).astype(np.float32)
    ours_visual = np.asarray(encode(cfg, params, pixels))
    with torch.no_grad():
        video = torch.from_numpy(pixels).permute(0, 3, 1, 2)[None]
        feats = ref.model.get_video_features(video, vision_feature_layer=-1,
                                             vision_feature_select_strategy="full").pooler_output
    assert rel_err(ours_visual, feats[0, :-1].numpy().reshape(2, tpf, d)) < TOL  # HF appends an image_newline
    ids = rng.integers(0, cfg.llm.vocab_size, (1, 200)).astype(np.int32)
    embeds = np.asarray(M.embed_tokens(cfg, params, ids))
    embeds = np.concatenate([embeds[:, :10], ours_visual.reshape(1, -1, d), embeds[:, 10:]], axis=1)
    with torch.no_grad():
        expected = ref(inputs_embeds=torch.from_numpy(embeds)).logits.numpy()
    assert rel_err(np.asarray(logits_fn(cfg, params, embeds)), expected) < TOL


@pytest.mark.parametrize("layout", ["streamvln", "onevision"])
@pytest.mark.parametrize("source, dtype", [("f32", None), ("bf16_tied", None), ("bf16_tied", "float32")])
def test_convert_of_export_gives_back_the_checkpoint_bit_for_bit(layout, source, dtype, root, request):
    ckpt = request.getfixturevalue(f"ckpt_{source}")
    cfg, params = M.load_pretrained(ckpt)
    dst = root / f"rt-{layout}-{source}-{dtype}"
    report = export(ckpt, dst, layout, dtype=dtype, max_shard_bytes=200_000, progress=False)
    assert len(report.files) > 1 and (dst / "model.safetensors.index.json").is_file()
    names = tensors(dst)
    assert report.tied == (source == "bf16_tied") == (not any(k.endswith("lm_head.weight") for k in names))
    config = json.loads((dst / "config.json").read_text())
    assert config.get("text_config", config)["tie_word_embeddings"] == report.tied
    assert config.get("text_config", config)["rope_theta"] == cfg.llm.rope_theta  # what transformers 4 reads
    assert {str(t.dtype) for t in names.values()} == {dtype or cfg.param_dtype}
    back = convert(dst, root / f"{dst.name}-jax", dtype=cfg.param_dtype, progress=False)
    assert dataclasses.replace(back.config, dtype=cfg.dtype) == cfg  # convert sets dtype = param_dtype
    assert same_params(M.load_pretrained(root / f"{dst.name}-jax")[1], params)


@pytest.mark.parametrize("case", ["4.57.1/save_pretrained", "installed/save_pretrained"])
def test_export_of_convert_gives_back_transformers_tensors_bit_for_bit(case, root):
    if case.startswith("installed"):  # written by the installed transformers' save_pretrained (hf5 names)
        src = root / "hf5"
        write_tiny_torch_checkpoint(src, layout="hf5", seed=3, dtype="float32")
    else:
        src = DATA / "transformers_4.57.1" / "save_pretrained"
    layout, name = open_source(src).layout, case.replace("/", "-")
    original = {to_llava_name(k, layout): v for k, v in tensors(src).items()}
    dtype = {str(v.dtype) for v in original.values()}.pop()
    unused = {to_llava_name(u, layout) for u in convert(src, root / f"{name}-jax", dtype=dtype, progress=False).unused}
    export(root / f"{name}-jax", root / f"{name}-back", "onevision", progress=False)
    exported = {to_llava_name(k, "hf_legacy"): v for k, v in tensors(root / f"{name}-back").items()}
    # what convert did not read: post_layernorm, image_newline, SigLIP layers past vision_feature_layer
    not_read = (VISION_PREFIX + "post_layernorm", VISION_PREFIX + "encoder.layers.", "model.image_newline")
    assert all(u.startswith(not_read) for u in unused)
    assert set(exported) <= set(original) and set(original) - set(exported) <= unused
    for key in set(original) - unused:  # everything convert read comes back bit for bit
        assert exported[key].dtype == original[key].dtype and np.array_equal(exported[key], original[key]), key


# docs/streamvln_facts.md, "Checkpoint layouts": the LLaVA / StreamVLN release's tensors (SigLIP's own module names)
RELEASE_VISION = ["embeddings.patch_embedding.weight", "embeddings.patch_embedding.bias",
                  "embeddings.position_embedding.weight", "post_layernorm.weight", "post_layernorm.bias"]
RELEASE_VISION_LAYER = [f"{m}.{p}" for m in ("layer_norm1", "layer_norm2", "self_attn.q_proj", "self_attn.k_proj",
                                             "self_attn.v_proj", "self_attn.out_proj", "mlp.fc1", "mlp.fc2")
                        for p in ("weight", "bias")]
RELEASE_LLM_LAYER = ([f"self_attn.{x}_proj.{p}" for x in "qkv" for p in ("weight", "bias")]
                     + ["self_attn.o_proj.weight", "input_layernorm.weight", "post_attention_layernorm.weight"]
                     + [f"mlp.{x}_proj.weight" for x in ("gate", "up", "down")])
RELEASE_OTHER = ["model.embed_tokens.weight", "model.norm.weight", "lm_head.weight", "model.image_newline",
                 "model.mm_projector.0.weight", "model.mm_projector.0.bias", "model.mm_projector.2.weight",
                 "model.mm_projector.2.bias"]
# docs/streamvln_facts.md, "Checkpoint config fields"
RELEASE_CONFIG = {"mm_hidden_size", "mm_vision_tower", "mm_projector_type", "mm_patch_merge_type",
                  "mm_spatial_pool_mode", "hidden_size", "intermediate_size", "num_hidden_layers",
                  "num_attention_heads", "num_key_value_heads", "vocab_size", "rope_theta", "rms_norm_eps",
                  "tie_word_embeddings"}


def test_streamvln_export_has_the_release_names_and_config_keys(root, ckpt_f32):
    dst = root / "streamvln"
    assert cli_main(["export", str(ckpt_f32), str(dst), "--layout", "streamvln", "--no-progress"]) == 0
    cfg = M.load_model_config(ckpt_f32)
    v, c = cfg.vision, cfg.llm
    expected = set(RELEASE_OTHER) | {VISION_PREFIX + n for n in RELEASE_VISION}
    expected |= {f"{VISION_PREFIX}encoder.layers.{i}.{n}" for i in range(v.num_layers) for n in RELEASE_VISION_LAYER}
    expected |= {f"model.layers.{i}.{n}" for i in range(c.num_layers) for n in RELEASE_LLM_LAYER}
    found = tensors(dst)
    assert set(found) == expected
    assert found["model.embed_tokens.weight"].shape == (c.vocab_size, c.hidden_size)
    assert found[VISION_PREFIX + "embeddings.patch_embedding.weight"].shape == (v.hidden_size, 3, v.patch_size,
                                                                                v.patch_size)
    config = json.loads((dst / "config.json").read_text())
    assert RELEASE_CONFIG <= set(config)
    assert (config["mm_projector_type"], config["mm_hidden_size"], config["num_hidden_layers"]) == (
        "mlp2x_gelu", v.hidden_size, c.num_layers)
    assert re.search(rf"patch{v.patch_size}-{v.image_size}$", config["mm_vision_tower"])
    generation = json.loads((dst / "generation_config.json").read_text())
    assert generation["do_sample"] is False and generation["eos_token_id"] == config["eos_token_id"]


def test_bad_input_is_one_line_and_leaves_nothing(root, ckpt_f32, tmp_path, capsys):
    (root / "taken").mkdir(exist_ok=True)
    cases = [([str(tmp_path / "missing"), str(tmp_path / "a"), "--layout", "onevision"], "checkpoint folder not found"),
             ([str(tmp_path), str(tmp_path / "b"), "--layout", "streamvln"], "no model.yaml"),
             ([str(ckpt_f32), str(ckpt_f32), "--layout", "streamvln"], "the destination is the source folder"),
             ([str(ckpt_f32), str(root / "taken"), "--layout", "streamvln"], "already exists")]
    for argv, message in cases:
        capsys.readouterr()
        assert cli_main(["export", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    with pytest.raises(UserError, match="--layout 'llava'"):
        export(ckpt_f32, tmp_path / "c", "llava")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    # a checkpoint whose params are unreadable fails while writing: no DST, no temporary folder beside it
    broken = tmp_path / "broken"
    (broken / "params").mkdir(parents=True)
    (broken / "model.yaml").write_text((ckpt_f32 / "model.yaml").read_text())
    for message in ("params/_METADATA: not found", "cannot read param"):
        capsys.readouterr()
        assert cli_main(["export", str(broken), str(tmp_path / "out"), "--layout", "onevision"]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]
        (broken / "params" / "_METADATA").write_text((ckpt_f32 / "params" / "_METADATA").read_text())


def test_transformers_greedy_actions_equal_our_agent_on_an_episode(onevision, ckpt_f32, tmp_path):
    """Our StreamingAgent is called at the turns of one recorded episode (release-format trajectory folder, JPEG
    frames; a turn every actions_per_turn steps, one window, train prompt style); the transformers model, given
    the same dialogue (its own embeddings, its own visual tokens of the same frames), picks the same greedy action
    at every decision. tools/check_export_actions.py runs the same check on a trained model."""
    from train_helpers import write_action_coded_dataset

    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.convert.reference import agent_turns, transformers_turn_actions
    from streamvln_jax.data.trajectories import load_frame, load_trajectories
    from streamvln_jax.text.tokenizer import load_tokenizer

    _, ref, _ = onevision
    cfg, params = M.load_pretrained(ckpt_f32)
    tokenizer = load_tokenizer(ckpt_f32)
    steps = TURNS * CFG.agent.actions_per_turn
    episode = load_trajectories([write_action_coded_dataset(tmp_path, episodes=1, length=steps)]).episodes[0]
    frames = [load_frame(p) for p in episode.frame_paths[::CFG.agent.actions_per_turn]]  # a turn every 4 steps
    turns, ours = agent_turns(StreamingAgent(CFG, params, tokenizer, batch_size=1), episode.instructions[0], frames)
    assert len(ours) == steps and all(a > 0 for a in ours)  # a never-stop head: every turn has 4 actions
    assert transformers_turn_actions(ref, tokenizer, episode.instructions[0], turns) == ours
