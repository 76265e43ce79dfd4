"""Tokenizers: the real Qwen2 tokenizer (from a checkpoint folder, or built from Qwen2's vocab.json + merges.txt),
or a tiny byte-level BPE built in code.

How action text is tokenised (read this before building prompts in the agent):
  An assistant turn's content is `actions_to_text(actions)`, the symbols concatenated with no separator
  ("↑↑←←", "↑STOP"; docs/streamvln_facts.md, "Actions"), encoded as ordinary text, exactly as the official
  `preprocess_qwen` does. With the real Qwen2 vocabulary every action is one token (STOP 50669, ↑ 76286,
  ← 71858, → 51018) and no merge joins two actions: "↑↑↑↑" is four tokens, "↑STOP" two
  (tests/test_text_qwen2.py checks it on the real files). The tiny tokenizer has the same property by
  construction (every action string is an added token). Still, build teacher-forced turns with
  `dialogue.encode_actions` rather than by concatenating per-action ids, and parse generated text with the
  regex `STOP|↑|←|→` after decoding, as the official evaluation does (docs/streamvln_facts.md, "Actions"), so a
  tokenizer with other merges stays correct.
"""

from __future__ import annotations

import os
from typing import Iterable, NamedTuple

from streamvln_jax.config import read_json_object
from streamvln_jax.errors import UserError
from streamvln_jax.text import strings

ENDOFTEXT = "<|endoftext|>"
IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
IMAGE_TOKEN = "<image>"
MEMORY_TOKEN = "<memory>"
# docs/streamvln_facts.md, "Actions": ids 0 STOP, 1 ↑ forward, 2 ← left, 3 → right.
ACTION_STRINGS = ("STOP", "↑", "←", "→")

# Qwen2's pre-tokenizer split (the pattern in its tokenizer.json), so the tiny BPE splits text as Qwen2 does.
QWEN2_SPLIT_PATTERN = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
)
TINY_SPECIAL_TOKENS = (ENDOFTEXT, IM_START, IM_END, IMAGE_TOKEN)


class SpecialIds(NamedTuple):
    im_start: int
    im_end: int
    newline: int
    pad: int
    eos: int


# The files of a checkpoint's tokenizer (a folder may hold any subset; `convert` and `save_pretrained` copy these).
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json", "merges.txt", "special_tokens_map.json",
                   "added_tokens.json", "chat_template.jinja", "chat_template.json", "generation_config.json")


def load_tokenizer(path: str | os.PathLike):
    """The tokenizer of a local folder; no hub access. With a tokenizer.json (what transformers' fast tokenizers
    save): a `TokenizerFile`; without one (vocab.json + merges.txt only): transformers' AutoTokenizer."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise UserError(f"tokenizer folder not found: {path}")
    if os.path.isfile(os.path.join(path, "tokenizer.json")):
        tokenizer = TokenizerFile(path)
    else:
        from transformers import AutoTokenizer

        try:
            tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True, use_fast=True)
        except (OSError, ValueError) as e:
            raise UserError(f"{path}: cannot load a tokenizer ({type(e).__name__}: {e})") from None
    for token in (IM_START, IM_END):
        if tokenizer.convert_tokens_to_ids(token) in (None, tokenizer.unk_token_id):
            raise UserError(f"{path}: the tokenizer lacks the Qwen2 special token {token}")
    return tokenizer


class TokenizerFile:
    """A folder's tokenizer.json read with the `tokenizers` library, with the part of transformers' tokenizer
    interface this project uses: encode, decode, convert_tokens_to_ids / convert_ids_to_tokens, the pad, eos and
    unk ids (named in tokenizer_config.json or special_tokens_map.json), len() and save_pretrained (copies the
    folder's tokenizer files). transformers itself loads the same tokenizer.json, but importing it (and torch,
    when installed) took ~3 s of each process here; this takes milliseconds. tests/test_text_tokenizer.py (tiny)
    and tests/test_text_qwen2.py (the real Qwen2 tokenizer) check both give the same ids, text and special ids."""

    def __init__(self, folder: str):
        from tokenizers import Tokenizer

        self.folder = folder
        file = os.path.join(folder, "tokenizer.json")
        try:
            self.backend = Tokenizer.from_file(file)
        except Exception as e:  # tokenizers raises plain Exceptions for malformed files
            raise UserError(f"{file}: not a tokenizers file ({e})") from None
        named = {}
        for name in ("special_tokens_map.json", "tokenizer_config.json"):  # the config's names win
            if os.path.isfile(os.path.join(folder, name)):
                named.update(read_json_object(os.path.join(folder, name)))
        self.pad_token_id, self.eos_token_id, self.unk_token_id = (
            self._named_id(named, key, file) for key in ("pad_token", "eos_token", "unk_token"))

    def _named_id(self, named: dict, key: str, file: str) -> int | None:
        token = named.get(key)
        if isinstance(token, dict):  # transformers 4 writes {"content": ..., "lstrip": ...}
            token = token.get("content")
        if token is None:
            return None
        token_id = self.backend.token_to_id(token)
        if token_id is None:
            raise UserError(f"{self.folder}: {key} {token!r} is not in {file}")
        return token_id

    def __len__(self) -> int:
        return self.backend.get_vocab_size(with_added_tokens=True)

    def encode(self, text: str, add_special_tokens: bool = True) -> list[int]:
        return self.backend.encode(text, add_special_tokens=add_special_tokens).ids

    def decode(self, ids, skip_special_tokens: bool = False) -> str:
        # no clean_up_tokenization_spaces: transformers 5 skips it for BPE, and Qwen2's config turns it off
        return self.backend.decode(list(ids), skip_special_tokens=skip_special_tokens)

    def convert_tokens_to_ids(self, tokens):
        if isinstance(tokens, str):
            token_id = self.backend.token_to_id(tokens)
            return self.unk_token_id if token_id is None else token_id
        return [self.convert_tokens_to_ids(t) for t in tokens]

    def convert_ids_to_tokens(self, ids):
        if isinstance(ids, int):
            return self.backend.id_to_token(ids)
        return [self.backend.id_to_token(int(i)) for i in ids]

    def save_pretrained(self, out_dir: str) -> None:
        os.makedirs(out_dir, exist_ok=True)
        copy_tokenizer_files(self.folder, out_dir)


def copy_tokenizer_files(src_dir: str | os.PathLike, dst_dir: str | os.PathLike) -> list[str]:
    """Copies the TOKENIZER_FILES that src_dir has into dst_dir; returns their names."""
    import shutil

    copied = []
    for name in TOKENIZER_FILES:
        src, dst = os.path.join(src_dir, name), os.path.join(dst_dir, name)
        if os.path.isfile(src):
            if not (os.path.exists(dst) and os.path.samefile(src, dst)):
                shutil.copy2(src, dst)
            copied.append(name)
    return copied


def single_token_id(tokenizer, text: str) -> int:
    """The id of `text`, which must encode to exactly one token."""
    ids = tokenizer.encode(text, add_special_tokens=False)
    if len(ids) != 1:
        raise ValueError(f"{text!r} must be a single token for this tokenizer, it encodes to {ids}")
    return ids[0]


def action_token_ids(tokenizer) -> tuple[int, int, int, int]:
    """Token ids of STOP, ↑, ←, → (action ids 0..3), found by encoding each string, never hard-coded."""
    return tuple(single_token_id(tokenizer, s) for s in ACTION_STRINGS)  # type: ignore[return-value]


def special_ids(tokenizer) -> SpecialIds:
    im_start = single_token_id(tokenizer, IM_START)
    im_end = single_token_id(tokenizer, IM_END)
    newline = single_token_id(tokenizer, "\n")  # 198 in Qwen2 (docs/streamvln_facts.md, "Special tokens")
    # docs/streamvln_facts.md, "Special tokens": pad is <|endoftext|>, eos <|im_end|> in LLaVA-Video-7B-Qwen2.
    pad = tokenizer.pad_token_id
    if pad is None:
        pad = single_token_id(tokenizer, ENDOFTEXT)
    eos = tokenizer.eos_token_id if tokenizer.eos_token_id is not None else im_end
    return SpecialIds(im_start=im_start, im_end=im_end, newline=newline, pad=int(pad), eos=int(eos))


# The tokens a StreamVLN / LLaVA-Video-7B-Qwen2 tokenizer adds after Qwen2's 151,643 BPE tokens, in id order
# (151643..151647); <memory> is added by StreamVLN's preprocessing (docs/streamvln_facts.md, "Special tokens").
QWEN2_ADDED_TOKENS = (ENDOFTEXT, IM_START, IM_END, IMAGE_TOKEN, MEMORY_TOKEN)


def build_qwen2_tokenizer(vocab_file: str | os.PathLike, merges_file: str | os.PathLike,
                          out_dir: str | os.PathLike | None = None):
    """The tokenizer of a StreamVLN checkpoint from Qwen2's byte-level BPE files: NFC, Qwen2's split regex,
    byte-level BPE, then <|endoftext|> (pad), <|im_start|>, <|im_end|> (eos), <image>, <memory> as special
    tokens with the next ids. Saved with save_pretrained (plus vocab.json and merges.txt) when out_dir is given."""
    import shutil

    from tokenizers import (
        AddedToken,
        Regex,
        Tokenizer,
        decoders,
        models,
        normalizers,
        pre_tokenizers,
    )
    from transformers import PreTrainedTokenizerFast

    for path in (vocab_file, merges_file):
        if not os.path.isfile(path):
            raise UserError(f"{path}: not found (Qwen2 vocab.json and merges.txt are needed)")
    try:
        bpe = Tokenizer(models.BPE.from_file(os.fspath(vocab_file), os.fspath(merges_file)))
    except Exception as e:  # tokenizers raises plain Exceptions for malformed files
        raise UserError(f"{vocab_file}, {merges_file}: not a byte-level BPE vocabulary ({e})") from None
    first_added = bpe.get_vocab_size()
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(QWEN2_SPLIT_PATTERN), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    bpe.decoder = decoders.ByteLevel()
    bpe.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in QWEN2_ADDED_TOKENS])
    ids = [bpe.token_to_id(t) for t in QWEN2_ADDED_TOKENS]
    if ids != list(range(first_added, first_added + len(ids))):
        raise UserError(f"{vocab_file}: already holds some of {QWEN2_ADDED_TOKENS} (ids {ids})")
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=bpe, eos_token=IM_END, pad_token=ENDOFTEXT,
                                        additional_special_tokens=[IM_START, IM_END], model_max_length=32768,
                                        padding_side="right")
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        tokenizer.save_pretrained(os.fspath(out_dir))
        shutil.copyfile(vocab_file, os.path.join(out_dir, "vocab.json"))
        shutil.copyfile(merges_file, os.path.join(out_dir, "merges.txt"))
    return tokenizer


def _tiny_training_corpus(texts: Iterable[str]) -> list[str]:
    fixed = [strings.SYSTEM_MESSAGE, strings.INSTRUCTION_PROMPT, *strings.MEMORY_PHRASES.values(), *strings.CONJUNCTIONS]
    fixed += ["system\n", "user\n", "assistant\n"]
    return fixed + [t for t in texts]


def build_tiny_tokenizer(texts: Iterable[str], vocab_size: int = 1024, out_dir: str | os.PathLike | None = None):
    """A small byte-level BPE with Qwen2's split regex and special tokens, trained here on `texts` plus the
    dialogue's fixed strings. len(tokenizer) <= vocab_size (the BPE gets what the added tokens leave).

    Added tokens: <|endoftext|> (pad), <|im_start|>, <|im_end|> (eos), <image> as special tokens, and the
    action strings "STOP", "↑", "←", "→" as plain added tokens, so each is exactly one token and "↑↑" never
    merges. "\\n" is a byte of the alphabet and Qwen2's regex isolates newlines, so it is one token.
    Saved with save_pretrained when out_dir is given (read back with load_tokenizer).
    """
    from tokenizers import (
        AddedToken,
        Regex,
        Tokenizer,
        decoders,
        models,
        pre_tokenizers,
        trainers,
    )
    from transformers import PreTrainedTokenizerFast

    num_added = len(TINY_SPECIAL_TOKENS) + len(ACTION_STRINGS)
    alphabet = pre_tokenizers.ByteLevel.alphabet()
    if vocab_size < len(alphabet) + num_added:
        raise ValueError(f"vocab_size={vocab_size} is too small: the byte alphabet and added tokens need {len(alphabet) + num_added}")
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(QWEN2_SPLIT_PATTERN), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size - num_added, initial_alphabet=alphabet, show_progress=False)
    bpe.train_from_iterator(_tiny_training_corpus(texts), trainer)
    # Added after training so, as in Qwen2, the special ids follow the BPE vocabulary.
    bpe.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in TINY_SPECIAL_TOKENS])
    bpe.add_tokens([AddedToken(t, special=False, normalized=False) for t in ACTION_STRINGS])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        eos_token=IM_END,
        pad_token=ENDOFTEXT,
        additional_special_tokens=[IM_START, IM_END],
        model_max_length=32768,
        padding_side="right",
    )
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        tokenizer.save_pretrained(os.fspath(out_dir))
    return tokenizer
