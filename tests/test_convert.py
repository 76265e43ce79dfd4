"""The converter end to end on tiny checkpoints written by make-tiny's numpy writer (llava, hf_legacy, hf4_state_dict;
tests/test_convert_layouts.py has the layouts transformers itself writes).

Parity is against transformers' modules holding the weights read straight from the written safetensors
(safetensors.numpy.load_file + the layout renames), float32; recorded tolerance: relative error <= 1e-4."""

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from streamvln_jax import model as M
from streamvln_jax.cli import main as cli_main
from streamvln_jax.config import load_config
from streamvln_jax.convert.converter import convert
from streamvln_jax.convert.mapping import detect_layout, params_from_state_dict, to_llava_name
from streamvln_jax.convert.tiny_writer import padded_vocab, write_tiny_torch_checkpoint
from streamvln_jax.errors import UserError
from torch_reference import Reference, rel_err

TOL = 1e-4
LAYOUTS = {"llava": 1, "hf_legacy": 2, "hf4_state_dict": 3}  # layout -> number of safetensors shards
TINY = load_config(Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml").model

encode = jax.jit(M.encode_frames, static_argnums=0)
logits_fn = jax.jit(M.lm_logits, static_argnums=0)


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("src")
    for layout, shards in LAYOUTS.items():
        write_tiny_torch_checkpoint(root / layout, layout=layout, shards=shards, seed=1)
    return root


@pytest.fixture(scope="module")
def converted(sources, tmp_path_factory):
    root = tmp_path_factory.mktemp("dst")
    reports = {layout: convert(sources / layout, root / layout, dtype="float32", progress=False)
               for layout in LAYOUTS}
    return root, reports


def torch_layout_tensors(folder: Path) -> dict[str, np.ndarray]:
    """All tensors of a checkpoint folder, plainly: every *.safetensors file loaded whole."""
    out = {}
    for f in sorted(folder.glob("*.safetensors")):
        out.update(load_file(str(f)))
    return out


def llava_state_dict(folder: Path, vocab: int) -> dict[str, np.ndarray]:
    tensors = torch_layout_tensors(folder)
    layout = detect_layout(tensors)
    named = {to_llava_name(k, layout): np.asarray(v, np.float32) for k, v in tensors.items()}
    for k in ("model.embed_tokens.weight", "lm_head.weight"):
        named[k] = named[k][:vocab]
    return named


def leaves_close(a, b):
    flat_a, flat_b = jax.tree.leaves_with_path(a), jax.tree.leaves_with_path(b)
    assert [p for p, _ in flat_a] == [p for p, _ in flat_b]
    return all(np.array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32))
               for (_, x), (_, y) in zip(flat_a, flat_b))


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_converted_model_matches_transformers(layout, sources, converted):
    dst_root, _ = converted
    cfg, params = M.load_pretrained(dst_root / layout)
    assert cfg == TINY  # dims inferred from config.json + shapes equal the config the writer used
    tensors = llava_state_dict(sources / layout, cfg.llm.vocab_size)
    ref = Reference.from_state_dict(cfg, tensors)
    # The streamed tree equals the in-memory mapping of the same weights, exactly.
    assert leaves_close(params, params_from_state_dict(cfg, tensors))

    rng = np.random.default_rng(7)
    pixels = rng.uniform(-1, 1, (2, cfg.vision.image_size, cfg.vision.image_size, 3)).astype(np.float32)
    ours_visual = np.asarray(encode(cfg, params, pixels))
    ref_visual = ref.encode_frames(pixels)
    assert ours_visual.shape == (2, cfg.tokens_per_frame, cfg.llm.hidden_size)
    assert rel_err(ours_visual, ref_visual) < TOL

    ids = rng.integers(0, cfg.llm.vocab_size, (1, 490)).astype(np.int32)
    splice = lambda text, vis: np.concatenate([text[:, :20], vis.reshape(1, -1, vis.shape[-1]), text[:, 20:]], 1)
    ours_embeds = splice(np.asarray(M.embed_tokens(cfg, params, ids)), ours_visual)
    ref_embeds = splice(ref.embed(ids), ref_visual)
    assert ours_embeds.shape[1] >= 512  # long enough for RoPE errors to show
    ours = np.asarray(logits_fn(cfg, params, ours_embeds))
    err = rel_err(ours, ref.logits(ref_embeds))
    assert err < TOL, err


def test_unused_keys_are_listed(converted):
    _, reports = converted
    vision = "vision_model.post_layernorm."
    assert set(reports["llava"].unused) == {"model.image_newline", f"model.vision_tower.vision_tower.{vision}weight",
                                            f"model.vision_tower.vision_tower.{vision}bias"}
    rows = f"rows {TINY.llm.vocab_size}..{padded_vocab(TINY.llm.vocab_size) - 1} (padded vocabulary)"
    assert f"language_model.lm_head.weight {rows}" in reports["hf_legacy"].unused
    assert f"model.language_model.embed_tokens.weight {rows}" in reports["hf4_state_dict"].unused
    assert "image_newline" in reports["hf_legacy"].unused


def test_cli_convert_prints_unused_and_copies_tokenizer(sources, tmp_path, capsys):
    from streamvln_jax.text.tokenizer import load_tokenizer

    assert cli_main(["convert", str(sources / "hf4_state_dict"), str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "hf4_state_dict layout" in out and "model.image_newline" in out and "padded vocabulary" in out
    tok = load_tokenizer(tmp_path / "out")
    assert len(tok) <= TINY.llm.vocab_size
    assert (tmp_path / "out" / "generation_config.json").is_file()


def test_bfloat16_conversion_loads_as_bfloat16(sources, converted, tmp_path):
    report = convert(sources / "llava", tmp_path / "bf16", progress=False)  # default dtype
    assert report.config.param_dtype == "bfloat16"
    cfg, params = M.load_pretrained(tmp_path / "bf16")
    assert cfg.param_dtype == "bfloat16" and cfg.dtype == "bfloat16"
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(params))
    _, params32 = M.load_pretrained(converted[0] / "llava")
    assert leaves_close(params, jax.tree.map(lambda x: x.astype(jnp.bfloat16), params32))


def test_make_tiny_layout_styles(sources):
    llava = json.loads((sources / "llava" / "config.json").read_text())
    assert llava["hidden_size"] == TINY.llm.hidden_size and "text_config" not in llava
    assert llava["vision_config"] == {"num_attention_heads": TINY.vision.num_heads}  # no other vision dims
    onevision = json.loads((sources / "hf4_state_dict" / "config.json").read_text())
    assert onevision["text_config"]["rope_theta"] == TINY.llm.rope_theta  # transformers 4 style
    index = json.loads((sources / "hf4_state_dict" / "model.safetensors.index.json").read_text())
    tensors = torch_layout_tensors(sources / "hf4_state_dict")
    assert set(index["weight_map"]) == set(tensors) and len(set(index["weight_map"].values())) == 3
    # Same seed, other layout: the same weights under other names.
    legacy = torch_layout_tensors(sources / "hf_legacy")
    assert np.array_equal(legacy["language_model.lm_head.weight"], tensors["lm_head.weight"])


def test_llava_config_without_vision_heads_defaults_to_so400m(sources, tmp_path):
    src = tmp_path / "src"
    write_tiny_torch_checkpoint(src, layout="llava", tokenizer=False)
    config = json.loads((src / "config.json").read_text())
    del config["vision_config"]
    (src / "config.json").write_text(json.dumps(config))
    report = convert(src, tmp_path / "dst", progress=False)
    assert report.config.vision.num_heads == 16


def test_frame_size_from_the_vision_tower_name(tmp_path):
    """SigLIP so400m sees 384 px frames as 27 patches of 14 px: the size comes from the config when it gives the
    position embedding's grid (here 8 patches: 112..125 px), else grid x patch with a note."""
    src = tmp_path / "src"
    write_tiny_torch_checkpoint(src, layout="llava", tokenizer=False)
    config = json.loads((src / "config.json").read_text())
    sizes = {}
    for tower in ("google/siglip-so400m-patch14-120", "google/siglip-so400m-patch14-384"):
        config["mm_vision_tower"] = tower
        (src / "config.json").write_text(json.dumps(config))
        report = convert(src, tmp_path / "dst", progress=False, overwrite=True)
        sizes[tower[-3:]] = report.config.vision.image_size, report.notes
    assert sizes["120"] == (120, [])
    assert sizes["384"][0] == 112 and "says 384 px" in sizes["384"][1][0]


# ------------------------------------------------------------------------------------------------------
# bad inputs: a clear message, nothing left behind


def _fresh_source(tmp_path: Path, layout="llava", shards=1) -> Path:
    src = tmp_path / "src"
    write_tiny_torch_checkpoint(src, layout=layout, shards=shards, tokenizer=False)
    return src


def _rewrite(file: Path, edit) -> None:
    tensors = load_file(str(file))
    edit(tensors)
    save_file(tensors, str(file))


def _assert_fails_cleanly(src: Path, dst: Path, pattern: str, capsys, existing: bool = False):
    before = sorted(p.name for p in dst.parent.iterdir())
    with pytest.raises(UserError, match=pattern):
        convert(src, dst, dtype="float32", progress=False)
    assert sorted(p.name for p in dst.parent.iterdir()) == before  # no DST, no DST.tmp-*
    assert dst.exists() == existing
    # The CLI prints it as one line and exits 2.
    assert cli_main(["convert", str(src), str(dst), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and re.search(pattern, err)
    assert sorted(p.name for p in dst.parent.iterdir()) == before


def test_error_missing_tensor(tmp_path, capsys):
    src = _fresh_source(tmp_path)
    name = "model.layers.1.mlp.up_proj.weight"
    _rewrite(src / "model.safetensors", lambda t: t.pop(name))
    (tmp_path / "out").mkdir()
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", rf"tensor {re.escape(name)} is missing", capsys)


def test_error_missing_tensor_named_in_source_layout(tmp_path, capsys):
    src = _fresh_source(tmp_path, layout="hf_legacy")
    name = "vision_tower.vision_model.encoder.layers.1.mlp.fc2.bias"
    _rewrite(src / "model.safetensors", lambda t: t.pop(name))
    (tmp_path / "out").mkdir()
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", rf"tensor {re.escape(name)} is missing", capsys)


def test_error_wrong_shape(tmp_path, capsys):
    src = _fresh_source(tmp_path)
    name = "model.layers.0.self_attn.k_proj.weight"
    _rewrite(src / "model.safetensors", lambda t: t.__setitem__(name, np.zeros((32, 128), np.float32)))
    (tmp_path / "out").mkdir()
    pattern = rf"tensor {re.escape(name)} has shape \[32, 128\], expected \[64, 128\]"
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", pattern, capsys)


def test_error_unknown_layout(tmp_path, capsys):
    src = _fresh_source(tmp_path)
    _rewrite(src / "model.safetensors", lambda t: t.update({f"backbone.{k}": t.pop(k) for k in list(t)}))
    (tmp_path / "out").mkdir()
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", "unknown checkpoint layout", capsys)


def test_error_unreadable_file(tmp_path, capsys):
    src = _fresh_source(tmp_path, layout="hf4_state_dict", shards=2)
    shard = src / "model-00002-of-00002.safetensors"
    shard.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not a header....")
    (tmp_path / "out").mkdir()
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", rf"{re.escape(str(shard))}: unreadable safetensors", capsys)
    shard.unlink()  # listed in the index but absent
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", rf"{re.escape(str(shard))}: safetensors file not found",
                          capsys)


def test_error_tensor_in_two_shards_or_not_where_the_index_says(tmp_path, capsys):
    src = _fresh_source(tmp_path, layout="hf4_state_dict", shards=2)
    first, second = src / "model-00001-of-00002.safetensors", src / "model-00002-of-00002.safetensors"
    name = sorted(load_file(str(first)))[0]
    copy = load_file(str(first))[name] + 1.0
    (tmp_path / "out").mkdir()
    _rewrite(second, lambda t: t.__setitem__(name, copy))  # a second, different copy in the later shard
    _assert_fails_cleanly(src, tmp_path / "out" / "dst",
                          rf"{re.escape(str(second))}: tensor {re.escape(name)} is also in {first.name}", capsys)
    _rewrite(first, lambda t: t.pop(name))  # now only in the second shard, which the index does not name
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", rf"{re.escape(str(second))}: tensor {re.escape(name)} is "
                          rf"in this shard but model\.safetensors\.index\.json lists it in {first.name}", capsys)


@pytest.mark.parametrize("value, pattern", [
    (np.float32("nan"), "holds 1 NaN/Inf values"), (np.float32("inf"), "holds 1 NaN/Inf values"),
    (np.int64(3), "has dtype I64, which cannot hold weights"), (np.bool_(True), "has dtype BOOL, which cannot"),
])
def test_error_values_or_dtypes_that_cannot_be_weights(tmp_path, capsys, value, pattern):
    src = _fresh_source(tmp_path)
    name = "model.layers.1.mlp.down_proj.weight"

    def spoil(tensors):
        if isinstance(value, np.floating):
            tensors[name][1, 2] = value
        else:
            tensors[name] = np.full(tensors[name].shape, value)

    _rewrite(src / "model.safetensors", spoil)
    (tmp_path / "out").mkdir()
    _assert_fails_cleanly(src, tmp_path / "out" / "dst",
                          rf"{re.escape(str(src / 'model.safetensors'))}: tensor {re.escape(name)} {pattern}", capsys)


def test_error_config_missing_or_invalid(tmp_path, capsys):
    src = _fresh_source(tmp_path)
    (tmp_path / "out").mkdir()
    (src / "config.json").write_text("{not json")
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", r"config\.json: not valid JSON", capsys)
    (src / "config.json").unlink()
    _assert_fails_cleanly(src, tmp_path / "out" / "dst", r"config\.json: not found", capsys)


def test_error_destination_exists_without_overwrite(tmp_path, capsys):
    src = _fresh_source(tmp_path)
    dst = tmp_path / "dst"
    dst.mkdir()
    (dst / "keep.txt").write_text("mine")
    _assert_fails_cleanly(src, dst, "already exists", capsys, existing=True)
    assert (dst / "keep.txt").read_text() == "mine"
    convert(src, dst, overwrite=True, progress=False)
    assert not (dst / "keep.txt").exists() and (dst / "model.yaml").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dst", "src"]


def test_failure_while_writing_removes_temp_dir(tmp_path, monkeypatch):
    import streamvln_jax.convert.converter as converter

    src = _fresh_source(tmp_path)

    def broken_save(path, cfg, params):
        Path(path, "model.yaml").write_text("partial")
        raise OSError("disk full")

    monkeypatch.setattr(converter, "save_checkpoint", broken_save)
    with pytest.raises(OSError, match="disk full"):
        convert(src, tmp_path / "dst", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def test_bfloat16_source_tensors(tmp_path):
    src = tmp_path / "src"
    write_tiny_torch_checkpoint(src, layout="hf5_state_dict", dtype="bfloat16", tokenizer=False)
    assert load_file(str(src / "model.safetensors"))["lm_head.weight"].dtype == ml_dtypes.bfloat16
    convert(src, tmp_path / "dst", dtype="float32", progress=False)
    cfg, params = M.load_pretrained(tmp_path / "dst")
    expected = params_from_state_dict(cfg, llava_state_dict(src, cfg.llm.vocab_size))
    assert leaves_close(params, expected)  # bf16 -> float32 is exact


# ------------------------------------------------------------------------------------------------------
# the make-tiny and parity commands


def test_cli_make_tiny_then_parity_passes(tmp_path, capsys):
    pytest.importorskip("torch")
    src, dst = tmp_path / "t", tmp_path / "t-jax"
    assert cli_main(["make-tiny", str(src), "--layout", "hf5", "--shards", "2"]) == 0
    assert (src / "model.safetensors.index.json").is_file()
    assert cli_main(["convert", str(src), str(dst), "--dtype", "float32", "--no-progress"]) == 0
    capsys.readouterr()
    assert cli_main(["parity", str(src), str(dst)]) == 0
    table = capsys.readouterr().out
    errors = {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+) rel\. error\s+(\S+)", table, re.M)}
    assert set(errors) == {"siglip_hidden", "encode_frames", "embeddings", "logits"}
    assert max(errors.values()) < TOL and "sequence 5" in table  # >= 512 tokens


def test_parity_detects_other_weights(sources, converted, capsys):
    # The converted llava checkpoint against a source written with another seed: must fail (exit 1).
    other = sources.parent / "other-seed"
    write_tiny_torch_checkpoint(other, layout="llava", seed=2, tokenizer=False)
    assert cli_main(["parity", str(other), str(converted[0] / "llava")]) == 1
    assert " NO" in capsys.readouterr().out
