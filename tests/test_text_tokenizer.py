"""The tiny byte-level BPE and the tokenizer helpers (action ids, special ids, save/load)."""

import json
import shutil
from pathlib import Path

import pytest
from data_helpers import INSTRUCTIONS, tiny_tokenizer

from streamvln_jax.errors import UserError
from streamvln_jax.text.tokenizer import (
    ACTION_STRINGS,
    TokenizerFile,
    action_token_ids,
    build_tiny_tokenizer,
    load_tokenizer,
    special_ids,
)


def test_action_strings_are_single_tokens_and_never_merge():
    tok = tiny_tokenizer()
    stop, up, left, right = action_token_ids(tok)
    assert len({stop, up, left, right}) == 4
    assert [tok.convert_ids_to_tokens(i) for i in (stop, up, left, right)] == list(ACTION_STRINGS)
    # Repeated arrows stay one token per action (the real Qwen2 BPE may merge them; see tokenizer.py).
    assert tok.encode("↑↑←←", add_special_tokens=False) == [up, up, left, left]
    assert tok.encode("↑STOP", add_special_tokens=False) == [up, stop]
    assert tok.encode("→→→→", add_special_tokens=False) == [right] * 4


def test_special_ids_and_newline():
    tok = tiny_tokenizer()
    ids = special_ids(tok)
    assert tok.convert_ids_to_tokens([ids.im_start, ids.im_end, ids.pad]) == ["<|im_start|>", "<|im_end|>", "<|endoftext|>"]
    # LLaVA-Video-7B-Qwen2: eos <|im_end|>, pad <|endoftext|> (docs/streamvln_facts.md, "Special tokens")
    assert ids.eos == ids.im_end
    assert tok.encode("\n", add_special_tokens=False) == [ids.newline]
    assert tok.encode("<image>", add_special_tokens=False) == [tok.convert_tokens_to_ids("<image>")]
    # Special ids follow the BPE vocabulary, as in Qwen2.
    assert min(ids.im_start, ids.im_end, ids.pad) > max(tok.encode("Go past the door.", add_special_tokens=False))


def test_vocab_size_is_an_upper_bound_and_too_small_is_refused():
    tok = build_tiny_tokenizer(INSTRUCTIONS * 20, vocab_size=300)
    assert len(tok) <= 300
    with pytest.raises(ValueError, match="vocab_size=100"):
        build_tiny_tokenizer(INSTRUCTIONS, vocab_size=100)


def test_save_and_load_round_trip(tmp_path):
    built = build_tiny_tokenizer(INSTRUCTIONS, vocab_size=600, out_dir=tmp_path / "tok")
    loaded = load_tokenizer(tmp_path / "tok")
    text = "<|im_start|>user\nGo past the red chair. you can see <image>.<|im_end|>\n↑↑STOP"
    assert loaded.encode(text, add_special_tokens=False) == built.encode(text, add_special_tokens=False)
    assert special_ids(loaded) == special_ids(built)
    assert action_token_ids(loaded) == action_token_ids(built)
    assert len(loaded) == len(built)


def test_load_tokenizer_errors_name_the_folder(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_tokenizer(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="empty"):
        load_tokenizer(tmp_path / "empty")


def test_tokenizer_file_equals_transformers_and_names_bad_files(tmp_path):
    """load_tokenizer's own reader of tokenizer.json against transformers' AutoTokenizer on the same folder (the
    real Qwen2 tokenizer: tests/test_text_qwen2.py), with clean_up_tokenization_spaces on and off (transformers 5
    ignores it for BPE tokenizers, and so do we); its save_pretrained copies the folder's files; bad files are
    named."""
    from transformers import AutoTokenizer

    folder = tmp_path / "tok"
    build_tiny_tokenizer(INSTRUCTIONS, vocab_size=600, out_dir=folder)
    texts = [*INSTRUCTIONS, "Go past the chair , then don't stop ! ok ? it's <image> <|im_end|>\n↑↑STOP", "zq#\t"]
    config = json.loads((folder / "tokenizer_config.json").read_text())
    for clean_up in (False, True):
        (folder / "tokenizer_config.json").write_text(json.dumps({**config, "clean_up_tokenization_spaces": clean_up}))
        ours, hf = load_tokenizer(folder), AutoTokenizer.from_pretrained(folder, local_files_only=True)
        for text in texts:
            ids = ours.encode(text, add_special_tokens=False)
            assert ids == hf.encode(text, add_special_tokens=False)
            assert ours.decode(ids) == hf.decode(ids), (clean_up, text)
        assert (ours.pad_token_id, ours.eos_token_id, ours.unk_token_id, len(ours)) == \
            (hf.pad_token_id, hf.eos_token_id, hf.unk_token_id, len(hf))
        tokens = ["<image>", "not-a-token"]
        assert ours.convert_tokens_to_ids(tokens) == hf.convert_tokens_to_ids(tokens)
    ours.save_pretrained(tmp_path / "copy")
    assert sorted(p.name for p in (tmp_path / "copy").iterdir()) == sorted(p.name for p in folder.iterdir())
    assert load_tokenizer(tmp_path / "copy").encode(texts[0]) == ours.encode(texts[0])

    (folder / "tokenizer_config.json").write_text(json.dumps({**config, "pad_token": "<pad>"}))
    with pytest.raises(UserError, match="pad_token '<pad>' is not in"):
        load_tokenizer(folder)
    (folder / "tokenizer_config.json").write_text("{")
    with pytest.raises(UserError, match="tokenizer_config.json: not valid JSON"):
        load_tokenizer(folder)
    (folder / "tokenizer.json").write_text("{}")
    with pytest.raises(UserError, match="tokenizer.json: not a tokenizers file"):
        load_tokenizer(folder)


# The ids transformers 4.57.1 itself gave for this text with tests/data/transformers_4.57.1/tokenizer, the folder
# its Qwen2TokenizerFast(vocab.json, merges.txt, eos <|im_end|>, pad <|endoftext|>, unk and bos None, specials
# <|im_start|> <|im_end|> <image> <memory>).save_pretrained wrote (the vocab and merges are a tiny tokenizer's).
HF4_TEXT = "<|im_start|>user\nwalk past the sofa ↑↑STOP<image><|im_end|>"
HF4_IDS = [394, 84, 296, 198, 86, 276, 74, 220, 386, 262, 316, 78, 69, 64, 220, 158, 228, 239, 158, 228, 239, 353, 350,
           395, 392]


def test_a_folder_transformers_4_saved_loads_with_its_ids_and_special_tokens(tmp_path):
    """transformers 4 names pad and eos as {"content": ...} objects in special_tokens_map.json and as strings in
    tokenizer_config.json; both are read."""
    from transformers import AutoTokenizer

    folder = Path(__file__).parent / "data" / "transformers_4.57.1" / "tokenizer"
    ours = load_tokenizer(folder)
    assert isinstance(ours, TokenizerFile)
    assert ours.encode(HF4_TEXT, add_special_tokens=False) == HF4_IDS
    assert (ours.pad_token_id, ours.eos_token_id, ours.unk_token_id) == (393, 392, None)
    hf = AutoTokenizer.from_pretrained(folder, local_files_only=True)  # transformers 5 on the same folder
    assert (hf.pad_token_id, hf.eos_token_id, len(hf)) == (ours.pad_token_id, ours.eos_token_id, len(ours))
    assert ours.decode(HF4_IDS) == hf.decode(HF4_IDS) == HF4_TEXT
    # special_tokens_map.json alone (its {"content": ...} objects) names the same ids
    shutil.copytree(folder, tmp_path / "map_only")
    (tmp_path / "map_only" / "tokenizer_config.json").unlink()
    alone = load_tokenizer(tmp_path / "map_only")
    assert (alone.pad_token_id, alone.eos_token_id) == (393, 392)
