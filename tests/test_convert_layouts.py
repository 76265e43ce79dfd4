"""Every checkpoint layout real tools write, produced by those tools, converted and compared with transformers.

* transformers 5 (installed): a tiny LlavaOnevisionForConditionalGeneration with odd dims, written with
  save_pretrained (layout hf5) and with safetensors.torch.save_file(model.state_dict()) (hf5_state_dict).
* transformers 4.57.1 and 4.45.2 (the version StreamVLN used): tests/data/transformers_<version>/, written by
  tools/make_layout_fixtures.py running that version (save_pretrained: hf_legacy; 4.57.1's state_dict:
  hf4_state_dict; 4.45.2's state_dict has the save_pretrained names); transformers 5 loads them as the reference.

Our encode_frames and lm_logits are compared with the transformers model's own vision tower + projector +
pooling (get_video_features) and its own forward (logits), float32; tolerance: relative error <= 1e-4.
"""

import json
import re
import struct
from pathlib import Path

import jax
import numpy as np
import pytest
import torch
import transformers
from safetensors.torch import save_file
from transformers import LlavaOnevisionConfig, LlavaOnevisionForConditionalGeneration

from streamvln_jax import model as M
from streamvln_jax.cli import main as cli_main
from streamvln_jax.config import load_config
from streamvln_jax.convert.converter import _set_path, _spec_shapes, convert, plan_reads
from streamvln_jax.convert.mapping import LAYOUTS, PREFIXES, detect_layout
from streamvln_jax.convert.reference import rel_err
from streamvln_jax.convert.source import infer_model_config, open_source
from streamvln_jax.convert.tiny_writer import write_tiny_torch_checkpoint
from streamvln_jax.errors import UserError
from streamvln_jax.text.tokenizer import build_qwen2_tokenizer

TOL = 1e-4
REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"

encode = jax.jit(M.encode_frames, static_argnums=0)
logits_fn = jax.jit(M.lm_logits, static_argnums=0)


def tiny_v5_model(seed: int = 0) -> LlavaOnevisionForConditionalGeneration:
    """Odd dims (SigLIP width 20 = 4 heads of 5, 5x5 patch grid; Qwen2 width 24 = 3 heads of 8, 1 kv head,
    vocabulary 301) and 3 SigLIP layers of which vision_feature_layer=-2 uses 2."""
    torch.manual_seed(seed)
    vision = dict(model_type="siglip_vision_model", hidden_size=20, intermediate_size=36, num_hidden_layers=3,
                  num_attention_heads=4, patch_size=7, image_size=35, vision_use_head=False)
    text = dict(model_type="qwen2", hidden_size=24, intermediate_size=44, num_hidden_layers=2, num_attention_heads=3,
                num_key_value_heads=1, head_dim=8, vocab_size=301, rms_norm_eps=1e-6, tie_word_embeddings=False,
                rope_parameters={"rope_type": "default", "rope_theta": 500_000.0}, max_position_embeddings=4096)
    config = LlavaOnevisionConfig(vision_config=vision, text_config=text, vision_feature_layer=-2,
                                  vision_feature_select_strategy="full", image_token_index=299, video_token_index=300,
                                  tie_word_embeddings=False)
    model = LlavaOnevisionForConditionalGeneration(config).eval()
    with torch.no_grad():  # non-trivial norms and biases
        for name, p in model.named_parameters():
            if "norm" in name or name.endswith("bias") or "newline" in name:
                p.add_(0.1 * torch.randn_like(p))
    return model


# case -> layout it must be detected as; "<transformers version>/<how it was written>"
CASES = {"5.27.1/save_pretrained": "hf5", "5.27.1/state_dict": "hf5_state_dict",
         "4.57.1/save_pretrained": "hf_legacy", "4.57.1/state_dict": "hf4_state_dict",
         "4.45.2/save_pretrained": "hf_legacy"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """{case: (source folder, the transformers model holding its weights, float32)}."""
    root = tmp_path_factory.mktemp("layouts")
    model = tiny_v5_model()
    model.save_pretrained(root / "save_pretrained")
    (root / "state_dict").mkdir()
    save_file(model.state_dict(), str(root / "state_dict" / "model.safetensors"))
    model.config.save_pretrained(root / "state_dict")
    assert transformers.__version__ == "5.27.1"  # the case names say which version wrote them
    out = {f"5.27.1/{sub}": (root / sub, model) for sub in ("save_pretrained", "state_dict")}
    for version in ("4.57.1", "4.45.2"):
        folder = DATA / f"transformers_{version}"
        ref = LlavaOnevisionForConditionalGeneration.from_pretrained(folder / "save_pretrained", dtype=torch.float32)
        for sub in ("save_pretrained", "state_dict"):
            if (folder / sub).is_dir():
                out[f"{version}/{sub}"] = (folder / sub, ref.eval())
    assert set(out) == set(CASES)
    return out


@pytest.fixture(scope="module")
def converted(written, tmp_path_factory):
    root = tmp_path_factory.mktemp("converted")
    out = {}
    for case, (src, _) in written.items():
        out[case] = root / case.replace("/", "_")
        convert(src, out[case], dtype="float32", progress=False)
    return out


def test_fixtures_were_written_by_those_transformers_versions():
    for case in CASES:
        version, sub = case.split("/")
        if version != "5.27.1":
            config = json.loads((DATA / f"transformers_{version}" / sub / "config.json").read_text())
            assert config["transformers_version"] == version


@pytest.mark.parametrize("case", list(CASES))
def test_layout_converts_and_matches_the_transformers_model(case, written, converted):
    src, ref = written[case]
    assert open_source(src).layout == CASES[case]
    cfg, params = M.load_pretrained(converted[case])
    hf = ref.config
    used = hf.vision_config.num_hidden_layers + 1 + hf.vision_feature_layer
    assert (cfg.vision.num_layers, cfg.vision.hidden_size, cfg.vision.grid) == (used, 20, 5)
    assert (cfg.llm.hidden_size, cfg.llm.num_heads, cfg.llm.num_kv_heads, cfg.llm.vocab_size) == (24, 3, 1, 301)
    assert cfg.llm.rope_theta == hf.text_config.rope_parameters["rope_theta"]

    rng = np.random.default_rng(3)
    pixels = rng.uniform(-1, 1, (3, 35, 35, 3)).astype(np.float32)
    ours_visual = np.asarray(encode(cfg, params, pixels))  # [frames, 9, 24]
    with torch.no_grad():
        video = torch.from_numpy(pixels).permute(0, 3, 1, 2)[None]  # [1, frames, 3, H, W]
        feats = ref.model.get_video_features(video, vision_feature_layer=hf.vision_feature_layer,
                                             vision_feature_select_strategy="full").pooler_output
    ref_visual = feats[0, :-1].numpy().reshape(ours_visual.shape)  # transformers appends one image_newline
    assert rel_err(ours_visual, ref_visual) < TOL

    ids = rng.integers(0, 299, (1, 520)).astype(np.int32)
    embeds = np.asarray(M.embed_tokens(cfg, params, ids))
    embeds = np.concatenate([embeds[:, :16], ours_visual.reshape(1, -1, 24), embeds[:, 16:]], axis=1)
    with torch.no_grad():
        ref_embeds = ref.get_input_embeddings()(torch.from_numpy(ids).long()).numpy()
        assert rel_err(embeds[:, :16], ref_embeds[:, :16]) < 1e-7
        expected = ref(inputs_embeds=torch.from_numpy(embeds)).logits.numpy()
    err = rel_err(np.asarray(logits_fn(cfg, params, embeds)), expected)
    assert err < TOL, err


def test_save_pretrained_and_state_dict_of_one_model_convert_to_the_same_params(converted):
    for a, b in (("5.27.1/save_pretrained", "5.27.1/state_dict"), ("4.57.1/save_pretrained", "4.57.1/state_dict")):
        pa, pb = M.load_pretrained(converted[a])[1], M.load_pretrained(converted[b])[1]
        assert jax.tree.all(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), pa, pb))


def test_detection_uses_every_layouts_own_keys(written):
    # The key sets transformers itself produces, in memory and saved, each detected as its own layout.
    model = written["5.27.1/save_pretrained"][1]
    assert detect_layout(model.state_dict()) == "hf5_state_dict"
    for case, (src, _) in written.items():
        assert open_source(src).layout == CASES[case]
    # Each layout's prefixes are distinct, and a LLaVA release name is only accounted for by the llava layout.
    assert len({tuple(p for p, _ in PREFIXES[layout]) for layout in LAYOUTS}) == len(LAYOUTS)
    assert detect_layout(["model.vision_tower.vision_tower.vision_model.embeddings.patch_embedding.weight",
                          "model.layers.0.mlp.up_proj.weight", "lm_head.weight"]) == "llava"


def test_unknown_layout_lists_the_three_closest_known_prefixes(written, tmp_path):
    src = tmp_path / "renamed"
    src.mkdir()
    state = {re.sub(r"^model\.", "net.", k): v for k, v in written["5.27.1/save_pretrained"][1].state_dict().items()}
    save_file(state, str(src / "model.safetensors"))
    written["5.27.1/save_pretrained"][1].config.save_pretrained(src)
    with pytest.raises(UserError, match="unknown checkpoint layout") as info:
        open_source(src)
    listed = re.findall(r"(\S+) \(([\w, ]+)\)", str(info.value).split("closest known prefixes are ")[1])
    assert len(listed) == 3, info.value
    # net.language_model.* and net.multi_modal_projector.* are one edit away from the state_dict names
    assert ("model.language_model.", "hf4_state_dict, hf5_state_dict") in listed
    assert ("model.multi_modal_projector.", "hf4_state_dict, hf5_state_dict") in listed


@pytest.mark.parametrize("layout", ["hf5", "hf5_state_dict"])
def test_make_tiny_writes_transformers_names_and_the_same_weights(layout, tmp_path, capsys):
    """make-tiny's transformers layouts hold exactly the names transformers writes, and the same values as its
    llava layout for the same seed (values depend only on seed and name)."""
    for lay in (layout, "llava"):
        assert cli_main(["make-tiny", str(tmp_path / lay), "--layout", lay, "--seed", "4"]) == 0
        assert cli_main(["convert", str(tmp_path / lay), str(tmp_path / f"{lay}-jax"), "--dtype", "float32",
                         "--no-progress"]) == 0
    assert f"({layout} layout)" in capsys.readouterr().out
    src = open_source(tmp_path / layout)
    model = LlavaOnevisionForConditionalGeneration.from_pretrained(tmp_path / layout, dtype=torch.float32)
    names = {info.name for info in src.tensors.values()}
    if layout == "hf5_state_dict":
        assert names == set(model.state_dict())
    else:  # transformers' own save of the model it just loaded
        model.save_pretrained(tmp_path / "resaved")
        assert names == {info.name for info in open_source(tmp_path / "resaved").tensors.values()}
    ours, llava = M.load_pretrained(tmp_path / f"{layout}-jax")[1], M.load_pretrained(tmp_path / "llava-jax")[1]
    assert jax.tree.all(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), ours, llava))


@pytest.mark.parametrize("layout, fixtures", [("hf_legacy", ("4.57.1/save_pretrained", "4.45.2/save_pretrained")),
                                              ("hf4_state_dict", ("4.57.1/state_dict",))])
def test_make_tiny_transformers_4_layouts_have_the_names_transformers_4_wrote(layout, fixtures, tmp_path):
    """transformers 5 cannot write these two, so make-tiny writes them with numpy: its tensor names, layer
    indices aside, are exactly the ones those transformers 4 versions wrote (tests/data)."""
    def names(folder: Path) -> set[str]:
        return {re.sub(r"\.\d+\.", ".N.", info.name) for info in open_source(folder).tensors.values()}

    write_tiny_torch_checkpoint(tmp_path / layout, layout=layout, tokenizer=False)
    for case in fixtures:
        version, sub = case.split("/")
        assert names(tmp_path / layout) == names(DATA / f"transformers_{version}" / sub), case


# ------------------------------------------------------------------------------------------------------
# 7B shapes, headers only: a padded embedding converts, and the result initialises training at 7B


def _header_only_safetensors(path: Path, shapes: dict[str, tuple[int, ...]]) -> None:
    """A valid bfloat16 safetensors file whose data is a sparse hole: the converter's header pass reads it
    without 15 GB of weights."""
    header, offset = {}, 0
    for name, shape in shapes.items():
        size = 2 * int(np.prod(shape))
        header[name] = {"dtype": "BF16", "shape": list(shape), "data_offsets": [offset, offset + size]}
        offset += size
    blob = json.dumps(header).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)) + blob)
        f.truncate(8 + len(blob) + offset)


def test_7b_shapes_padded_vocabulary_initialise_training(tmp_path):
    from streamvln_jax.model.params import abstract_params
    from streamvln_jax.train import trainer
    from streamvln_jax.train.optimizer import make_optimizer

    config = load_config(REPO / "configs" / "streamvln_7b.yaml")
    c, v = config.model.llm, config.model.vision
    text = dict(model_type="qwen2", hidden_size=c.hidden_size, intermediate_size=c.intermediate_size,
                num_hidden_layers=c.num_layers, num_attention_heads=c.num_heads, num_key_value_heads=c.num_kv_heads,
                vocab_size=152064, rope_parameters={"rope_type": "default", "rope_theta": 1_000_000.0},
                rms_norm_eps=1e-6, max_position_embeddings=32768, tie_word_embeddings=False)
    vision = dict(model_type="siglip_vision_model", hidden_size=1152, intermediate_size=4304, num_hidden_layers=26,
                  num_attention_heads=16, patch_size=14, image_size=384, vision_use_head=False)
    hf = LlavaOnevisionConfig(vision_config=vision, text_config=text, vision_feature_layer=-1,
                              vision_feature_select_strategy="full", image_token_index=151646, tie_word_embeddings=False)
    with torch.device("meta"):  # names and shapes from transformers, no memory
        shapes = {k: tuple(t.shape) for k, t in LlavaOnevisionForConditionalGeneration(hf).state_dict().items()}
    assert shapes["model.language_model.embed_tokens.weight"] == (152064, 3584)
    _header_only_safetensors(tmp_path / "model.safetensors", shapes)
    hf.save_pretrained(tmp_path)

    src = open_source(tmp_path)
    cfg = infer_model_config(src, "bfloat16")
    plan, _, unused = plan_reads(src, cfg)  # every tensor present with its expected shape
    assert src.layout == "hf5_state_dict" and cfg.llm.vocab_size == 152064 and (cfg.vision.grid, v.grid) == (27, 27)
    assert not any("padded vocabulary" in u for u in unused)  # rows == vocab_size: all kept, none sliced
    # more rows than the real tokenizer has tokens: fine, the tokenizer never produces the extra ids
    tok = build_qwen2_tokenizer(REPO / "tests/data/qwen2_tokenizer/vocab.json",
                                REPO / "tests/data/qwen2_tokenizer/merges.txt")
    assert len(tok) == 151648 < cfg.llm.vocab_size
    trainer._check_same_shapes(cfg, config)  # the gate before loading train.init_checkpoint
    # The buffers the converter fills (one per target, shapes from the inferred config) form the params of the
    # 7B training state the config expects: same tree, same shapes, optimizer state included.
    converted_tree: dict = {}
    for path, shape in _spec_shapes(cfg).items():
        _set_path(converted_tree, path, jax.ShapeDtypeStruct(shape, np.float32))
    assert set(_spec_shapes(cfg)) == {t.path for t in plan}
    optimizer = make_optimizer(config.train, 1000, config.model)
    def init(p):
        return p, optimizer.init(p)

    state = jax.eval_shape(init, converted_tree)
    expected = jax.eval_shape(init, abstract_params(config.model, config.train.master_dtype))
    assert jax.tree.structure(state) == jax.tree.structure(expected)
    assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(expected)))
    assert sum(int(np.prod(a.shape)) for a in jax.tree.leaves(converted_tree)) > 8e9  # about 8.0 B params


def test_tie_word_embeddings_config_without_lm_head(written, tmp_path):
    model = written["5.27.1/save_pretrained"][1]
    state = {k: v for k, v in model.state_dict().items() if k != "lm_head.weight"}
    save_file(state, str(tmp_path / "model.safetensors"))
    config = model.config.to_dict()
    config["text_config"]["tie_word_embeddings"] = True
    (tmp_path / "config.json").write_text(json.dumps(config))
    report = convert(tmp_path, tmp_path / "tied", dtype="float32", progress=False)
    assert any("tie_word_embeddings" in n for n in report.notes)
    _, params = M.load_pretrained(tmp_path / "tied")
    assert np.array_equal(np.asarray(params["llm"]["lm_head"]).T, np.asarray(params["llm"]["embed"]))

