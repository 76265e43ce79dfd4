"""The real Qwen2 tokenizer (tests/data/qwen2_tokenizer, built into a StreamVLN tokenizer folder) with the dialogue.

Exact token sequences are checked against a plain byte-level BPE written here from the definition (NFC, Qwen2's
split regex, GPT-2 byte-to-unicode map, lowest-rank merge first) over the same vocab.json and merges.txt, and
against ids stated in docs/streamvln_facts.md ("Special tokens", "Actions"). Real R2R-CE instructions are read
from ../shared/real/r2r_vlnce_v1-3/val_seen/ (skipped where that folder is absent).
"""

from __future__ import annotations

import functools
import gzip
import json
import re
import unicodedata
from pathlib import Path

import pytest
import regex

from streamvln_jax.agent.prompts import (
    make_layout,
    pad_ids,
    start_variants,
    turn_variants,
)
from streamvln_jax.agent.state import AgentStatic
from streamvln_jax.config import AgentConfig, load_config
from streamvln_jax.text import dialogue as D
from streamvln_jax.text.tokenizer import (
    QWEN2_SPLIT_PATTERN,
    TokenizerFile,
    action_token_ids,
    build_qwen2_tokenizer,
    load_tokenizer,
    special_ids,
)

REPO = Path(__file__).resolve().parents[1]
FILES = REPO / "tests" / "data" / "qwen2_tokenizer"
VAL_SEEN = REPO.parent / "shared" / "real" / "r2r_vlnce_v1-3" / "val_seen" / "val_seen.json.gz"
# docs/streamvln_facts.md, "Special tokens" / "Actions"
SPECIALS = {"<|endoftext|>": 151643, "<|im_start|>": 151644, "<|im_end|>": 151645, "<image>": 151646,
            "<memory>": 151647}
ACTIONS = {"STOP": 50669, "↑": 76286, "←": 71858, "→": 51018}
NEWLINE = 198


@pytest.fixture(scope="module")
def tok(tmp_path_factory):
    """Built from the vendored files, saved as a checkpoint's tokenizer folder, loaded back as the agent does."""
    folder = tmp_path_factory.mktemp("qwen2_tokenizer")
    build_qwen2_tokenizer(FILES / "vocab.json", FILES / "merges.txt", folder)
    return load_tokenizer(folder)


# ------------------------------------------------------------------------------------------------------
# the plain reference BPE


@functools.lru_cache(maxsize=1)
def _tables():
    vocab = json.loads((FILES / "vocab.json").read_text(encoding="utf-8"))
    lines = (FILES / "merges.txt").read_text(encoding="utf-8").splitlines()
    ranks = {tuple(line.split(" ")): i for i, line in enumerate(x for x in lines[1:] if x)}
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    byte_chars, extra = {}, 0
    for b in range(256):  # GPT-2's map: printable bytes are themselves, the others 256, 257, ...
        if b in printable:
            byte_chars[b] = chr(b)
        else:
            byte_chars[b] = chr(256 + extra)
            extra += 1
    return vocab, ranks, byte_chars


def _bpe_word(word: str, ranks: dict) -> list[str]:
    parts = list(word)
    while len(parts) > 1:
        pairs = [(ranks.get((a, b), float("inf")), i) for i, (a, b) in enumerate(zip(parts, parts[1:]))]
        rank, i = min(pairs)
        if rank == float("inf"):
            break
        parts[i:i + 2] = [parts[i] + parts[i + 1]]
    return parts


def reference_encode(text: str) -> list[int]:
    """Ids of `text`: the special strings by the table above, the rest by the plain BPE."""
    vocab, ranks, byte_chars = _tables()
    ids: list[int] = []
    for k, piece in enumerate(re.split("(" + "|".join(map(re.escape, SPECIALS)) + ")", text)):
        if k % 2:
            ids.append(SPECIALS[piece])
            continue
        for word in regex.findall(QWEN2_SPLIT_PATTERN, unicodedata.normalize("NFC", piece)):
            mapped = "".join(byte_chars[b] for b in word.encode("utf-8"))
            ids += [vocab[p] for p in _bpe_word(mapped, ranks)]
    return ids


def with_placeholders(ids: list[int]) -> list[int]:
    swap = {SPECIALS["<image>"]: D.IMAGE_PLACEHOLDER, SPECIALS["<memory>"]: D.MEMORY_PLACEHOLDER}
    return [swap.get(i, i) for i in ids]


# ------------------------------------------------------------------------------------------------------
# the tokenizer folder


def test_special_and_action_ids(tok):
    assert [tok.convert_tokens_to_ids(t) for t in SPECIALS] == list(SPECIALS.values())
    assert len(tok) == 151648 and len(_tables()[0]) == 151643
    assert special_ids(tok) == (151644, 151645, NEWLINE, 151643, 151645)  # pad <|endoftext|>, eos <|im_end|>
    assert action_token_ids(tok) == tuple(ACTIONS.values())
    assert tok.encode("\n", add_special_tokens=False) == [NEWLINE]


def test_actions_never_merge(tok):
    def enc(s):
        return tok.encode(s, add_special_tokens=False)

    assert enc("↑↑↑↑") == [ACTIONS["↑"]] * 4
    assert enc("↑STOP") == [ACTIONS["↑"], ACTIONS["STOP"]]
    # every turn of up to 4 actions: one token per action, in order
    for n in range(1, 5):
        for code in range(4 ** n):
            actions = [(code // 4 ** i) % 4 for i in range(n)]
            ids = D.encode_actions(tok, actions)
            assert ids == [action_token_ids(tok)[a] for a in actions], actions


def test_reference_bpe_agrees_on_text(tok):
    text = "Walk down the stairs, turn right (→) and wait near the 2nd bench. Don't stop!  \n\n Café  "
    assert tok.encode(text, add_special_tokens=False) == reference_encode(text)


# ------------------------------------------------------------------------------------------------------
# whole dialogues


INSTRUCTION = "Walk past the sofa, turn left at the kitchen and stop next to the fridge."


def test_training_dialogue_exact_tokens_and_labels(tok):
    turns, phrases = [[1, 1, 2, 2], [3, 1, 1, 1], [1, 0]], [1, 4, 6]
    sample = D.encode_window_dialogue(tok, INSTRUCTION, turns, True, phrases)
    text = (
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
        "<|im_start|>user\nYou are an autonomous navigation assistant. Your task is to " + INSTRUCTION +
        " Devise an action sequence to follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT "
        "(→) by 15 degrees, MOVE FORWARD (↑) by 25 centimeters, or STOP. These are your historical observations: "
        "<memory>. in front of you is <image>.<|im_end|>\n"
        "<|im_start|>assistant\n↑↑←←<|im_end|>\n"
        "<|im_start|>user\nyou are toward the <image>.<|im_end|>\n"
        "<|im_start|>assistant\n→↑↑↑<|im_end|>\n"
        "<|im_start|>user\nin your sight is <image>.<|im_end|>\n"
        "<|im_start|>assistant\n↑STOP<|im_end|>\n"
    )
    assert sample.input_ids == with_placeholders(reference_encode(text))
    assert sample.input_ids[:11] == [151644, 8948, 198, 2610, 525, 264, 10950, 17847, 13, 151645, 198]
    # Labels: assistant messages whole, plus "\n", <|im_start|>, <|im_end|> everywhere; nothing else.
    assistant = set()
    starts = [i for i, t in enumerate(sample.input_ids) if t == 151644]
    for s, e in zip(starts, [*starts[1:], len(sample.input_ids)]):
        if sample.input_ids[s + 1] == tok.convert_tokens_to_ids("assistant"):
            assistant |= set(range(s, e))
    expected = [t if i in assistant or t in (NEWLINE, 151644, 151645) else D.IGNORE_INDEX
                for i, t in enumerate(sample.input_ids)]
    assert sample.labels == expected
    supervised = tok.decode([t for i, t in enumerate(sample.labels) if i in assistant])
    assert supervised == "<|im_start|>assistant\n↑↑←←<|im_end|>\n<|im_start|>assistant\n→↑↑↑<|im_end|>\n" \
                         "<|im_start|>assistant\n↑STOP<|im_end|>\n"
    assert sum(t == D.IMAGE_PLACEHOLDER for t in sample.input_ids) == 3
    assert sample.input_ids.count(D.MEMORY_PLACEHOLDER) == 1


def _val_seen_instructions() -> list[str]:
    if not VAL_SEEN.is_file():
        pytest.skip(f"{VAL_SEEN} is absent (the real R2R-CE val_seen split lives outside the repository)")
    with gzip.open(VAL_SEEN, "rt") as f:
        return [e["instruction"]["instruction_text"] for e in json.load(f)["episodes"]]


def test_official_eval_prompt_of_a_real_instruction(tok):
    instruction = _val_seen_instructions()[0]
    start = D.encode_window_start(tok, instruction, True, 0, "official_eval")
    text = (
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
        "<|im_start|>user\nYou are an autonomous navigation assistant. Your task is to " + instruction +
        " Devise an action sequence to follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT "
        "(→) by 15 degrees, MOVE FORWARD (↑) by 25 centimeters, or STOP. These are your historical observations "
        "<memory>. you can see <image>.<|im_end|>\n"
        "<|im_start|>assistant\n<|im_end|>\n"
    )
    assert start == with_placeholders(reference_encode(text))
    turn = D.encode_turn_prompt(tok, 2, "official_eval")
    assert turn == with_placeholders(reference_encode(
        "<|im_start|>user\nthere is <image>.<|im_end|>\n<|im_start|>assistant\n<|im_end|>\n"))


# ------------------------------------------------------------------------------------------------------
# the agent's token budgets against real prompts


@pytest.mark.parametrize("style", ["train", "official_eval"])
def test_real_instructions_fit_the_instruction_budget(tok, style):
    """configs/streamvln_7b.yaml (= the default): the longest real val_seen instruction (112 tokens when this
    was written) with the system turn and instruction prompt fits, using at most 3/4 of the budget."""
    instructions = _val_seen_instructions()
    assert len(instructions) == 778
    lengths = [len(tok.encode(t, add_special_tokens=False)) for t in instructions]
    agent = load_config(REPO / "configs" / "streamvln_7b.yaml").agent
    assert agent.max_instruction_tokens == AgentConfig().max_instruction_tokens
    layout = make_layout(tok, style, agent.max_instruction_tokens)
    longest = instructions[max(range(len(lengths)), key=lengths.__getitem__)]
    need = max(len(v) for row in start_variants(tok, longest, style) for v in row)
    assert need <= layout.start_text, (need, layout.start_text)
    assert max(lengths) <= 0.75 * agent.max_instruction_tokens, max(lengths)


@pytest.mark.parametrize("style", ["train", "official_eval"])
def test_turn_budget_is_what_a_real_turn_needs(tok, style):
    layout = make_layout(tok, style, 0)
    turns = turn_variants(tok, style)
    # the previous reply's tail (last action, <|im_end|> and, in the training format, "\n") + the longest turn
    assert layout.turn_text == layout.tail + max(len(t) for t in turns)
    assert layout.tail == (3 if style == "train" else 2)
    pad_ids(turns, layout.turn_text - layout.tail, layout.pad, "turn prompt")  # fits


def test_rxr_length_instruction_is_a_clear_error_or_fits_a_larger_budget(tok):
    words = "walk forward past the long wooden table and the grey sofa then turn slightly to your left ".split()
    instruction = " ".join(words[i % len(words)] for i in range(600)) + "."
    n = len(tok.encode(instruction, add_special_tokens=False))
    assert 590 <= n <= 620
    layout = make_layout(tok, "train", AgentConfig().max_instruction_tokens)
    variants = [v for row in start_variants(tok, instruction, "train") for v in row]
    with pytest.raises(ValueError, match=r"agent.max_instruction_tokens: \d+ tokens exceed the budget of \d+"):
        pad_ids(variants, layout.start_text, layout.pad, "instruction too long for agent.max_instruction_tokens")
    # agent.max_instruction_tokens=640 holds it, and a whole 7B window still fits agent.cache_capacity
    config = load_config(REPO / "configs" / "streamvln_7b.yaml")
    for style in ("train", "official_eval"):
        big = make_layout(tok, style, 640)
        pad_ids([v for row in start_variants(tok, instruction, style) for v in row], big.start_text,
                big.pad, "start")
        static = AgentStatic(model=config.model, agent=config.agent, layout=big, batch_size=1)
        assert static.window_tokens <= config.agent.cache_capacity, (style, static.window_tokens)


def test_tokenizer_and_dialogue_do_not_import_each_other():
    import subprocess
    import sys

    code = ("import sys, streamvln_jax.text.tokenizer as t; t.build_tiny_tokenizer(['go left.'], vocab_size=300); "
            "print('streamvln_jax.text.dialogue' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("style", ["train", "official_eval"])
def test_every_real_instruction_keeps_a_reusable_prefix(tok, style):
    """agent.reuse_instruction_prefix keeps the system + instruction KV across windows: with the real tokenizer,
    every window-start variant of every real val_seen instruction begins with exactly those ids (start_variants
    raises otherwise), and what follows fits the layout's suffix budget."""
    from streamvln_jax.agent.prompts import instruction_prefix

    layout = make_layout(tok, style, AgentConfig().max_instruction_tokens)
    for instruction in _val_seen_instructions():
        prefix = instruction_prefix(tok, instruction)
        assert tok.decode(prefix).endswith(instruction + " Devise an action sequence to follow the instruction "
                                           "using the four actions: TURN LEFT (←) or TURN RIGHT (→) by 15 degrees, "
                                           "MOVE FORWARD (↑) by 25 centimeters, or STOP.")
        suffixes = [len(v) - len(prefix) for row in start_variants(tok, instruction, style) for v in row]
        assert max(suffixes) <= layout.start_suffix, (instruction, max(suffixes), layout.start_suffix)


def _transformers4_folder(folder: Path) -> Path:
    """vocab.json + merges.txt + the tokenizer_config.json transformers 4 writes for Qwen2Tokenizer (no
    tokenizer.json), with the five added tokens of docs/streamvln_facts.md, "Special tokens"."""
    folder.mkdir()
    for name in ("vocab.json", "merges.txt"):
        (folder / name).write_bytes((FILES / name).read_bytes())
    added = {str(i): {"content": t, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False,
                      "special": True} for t, i in SPECIALS.items()}
    config = {"tokenizer_class": "Qwen2Tokenizer", "added_tokens_decoder": added, "bos_token": None,
              "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>", "unk_token": None, "errors": "replace",
              "additional_special_tokens": ["<|im_start|>", "<|im_end|>"], "clean_up_tokenization_spaces": False,
              "model_max_length": 32768, "split_special_tokens": False}
    (folder / "tokenizer_config.json").write_text(json.dumps(config))
    return folder


def test_both_loaders_read_the_same_tokenizer(tok, tmp_path):
    """load_tokenizer reads a tokenizer.json itself (TokenizerFile, no transformers import) and hands a folder
    without one (vocab.json + merges.txt + a transformers 4 tokenizer_config.json) to transformers' AutoTokenizer.
    Both equal transformers' own load of the folder with tokenizer.json: ids of every real val_seen instruction
    and of a whole dialogue, decoded text, special ids, vocabulary size."""
    from transformers import AutoTokenizer

    assert isinstance(tok, TokenizerFile)
    hf = AutoTokenizer.from_pretrained(tok.folder, local_files_only=True)
    legacy = load_tokenizer(_transformers4_folder(tmp_path / "hf4"))
    assert not isinstance(legacy, TokenizerFile)
    dialogue = ("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\nWalk past the sofa , "
                "then don't stop ! <memory> you can see <image>.<|im_end|>\n<|im_start|>assistant\n↑↑←STOP<|im_end|>\n")
    texts = [*_val_seen_instructions(), dialogue, "  Café\u0301 2nd →→ \n\n", ""]
    for other in (hf, legacy):
        assert [other.encode(t, add_special_tokens=False) for t in texts] == \
            [tok.encode(t, add_special_tokens=False) for t in texts]
        assert special_ids(other) == special_ids(tok) and len(other) == len(tok)
        ids = tok.encode(dialogue, add_special_tokens=False)
        assert other.decode(ids) == tok.decode(ids) == dialogue
        assert other.convert_ids_to_tokens(ids) == tok.convert_ids_to_tokens(ids)
