"""Host-side prompt tables for the agent: every text piece it may need, tokenised once, with placeholders.

The device picks among them (observation phrase drawn on device, memory or not), so a whole episode can run
inside one jitted `lax.scan`. Text comes from `streamvln_jax.text.dialogue`, the same code that builds the
training samples, so the cache holds exactly the training token stream
(docs/streamvln_facts.md, "Dialogue template and labels").
"""

from __future__ import annotations

import dataclasses

import numpy as np

from streamvln_jax.text import dialogue
from streamvln_jax.text.strings import INSTRUCTION_PROMPT, INSTRUCTION_SLOT, SYSTEM_MESSAGE
from streamvln_jax.text.tokenizer import IM_START, action_token_ids, special_ids

NUM_PHRASES = len(dialogue.CONJUNCTIONS)


@dataclasses.dataclass(frozen=True)
class PromptLayout:
    """Static sizes of the agent's token chunks (all derived from the tokenizer and the config)."""

    start_text: int  # text budget of a window start (placeholders count 1)
    start_suffix: int  # text budget of a window start after the instruction prefix (`instruction_prefix`)
    turn_text: int  # text budget of a later turn: tail of the last reply + user turn + generation prompt
    tail: int  # tokens that close the previous reply (last action, <|im_end|>, maybe "\n")
    action_ids: tuple[int, int, int, int]
    im_end: int
    newline: int
    pad: int
    style: str


def _forced_header(tokenizer, style: str) -> list[int]:
    # official_eval: the prompt ends with an empty closed assistant turn; the model then writes a second
    # `<|im_start|>assistant\n` before the actions
    # (docs/streamvln_facts.md, "Quirks of the official code"). We force that header.
    return dialogue.encode_text(tokenizer, f"{IM_START}assistant\n") if style == "official_eval" else []


def instruction_prefix(tokenizer, instruction: str) -> list[int]:
    """Ids of the system turn and the first user turn up to the end of the instruction prompt: what every window
    start of an episode begins with (the memory phrase and the observation phrase follow it)."""
    user = INSTRUCTION_PROMPT.replace(INSTRUCTION_SLOT, instruction)
    return dialogue.encode_message(tokenizer, "system", SYSTEM_MESSAGE) + dialogue.encode_text(
        tokenizer, f"{IM_START}user\n{user}")


def start_variants(tokenizer, instruction: str, style: str) -> list[list[list[int]]]:
    """[has_memory][phrase] -> ids of a window start (system, first user turn, generation prompt). Every variant
    begins with `instruction_prefix` (checked: agent.reuse_instruction_prefix keeps those slots across windows)."""
    header = _forced_header(tokenizer, style)
    variants = [[dialogue.encode_window_start(tokenizer, instruction, bool(m), p, style) + header
                 for p in range(NUM_PHRASES)] for m in (0, 1)]
    prefix = instruction_prefix(tokenizer, instruction)
    if any(v[: len(prefix)] != prefix for row in variants for v in row):
        raise ValueError(f"prompt style {style!r}: the window-start prompts for instruction {instruction!r} do not "
                         f"all begin with the {len(prefix)} ids of system + instruction prompt, so their KV cannot "
                         "be reused across windows (the template in text/dialogue.py changed?)")
    return variants


def turn_variants(tokenizer, style: str) -> list[list[int]]:
    """[phrase] -> ids of a later turn's user message and generation prompt (without the reply tail)."""
    header = _forced_header(tokenizer, style)
    return [dialogue.encode_turn_prompt(tokenizer, p, style) + header for p in range(NUM_PHRASES)]


def make_layout(tokenizer, style: str, max_instruction_tokens: int) -> PromptLayout:
    ids = special_ids(tokenizer)
    empty = start_variants(tokenizer, "", style)
    start_text = max(len(v) for row in empty for v in row) + max_instruction_tokens
    # the text after the instruction prefix (memory and observation phrases, generation prompt): the same ids
    # for every instruction, so a prefix-reusing window start prefills at most this much text
    start_suffix = max(len(v) for row in empty for v in row) - len(instruction_prefix(tokenizer, ""))
    tail = 3 if style == "train" else 2  # last action + <|im_end|> (+ "\n" in the training format)
    turn_text = tail + max(len(v) for v in turn_variants(tokenizer, style))
    return PromptLayout(start_text=start_text, start_suffix=start_suffix, turn_text=turn_text, tail=tail,
                        action_ids=action_token_ids(tokenizer), im_end=ids.im_end, newline=ids.newline,
                        pad=ids.pad, style=style)


def pad_ids(seqs: list[list[int]], width: int, pad: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Right-pad id lists to `width`: (ids int32 [N, width], lengths int32 [N])."""
    lengths = np.asarray([len(s) for s in seqs], np.int32)
    if lengths.max() > width:
        raise ValueError(f"{what}: {int(lengths.max())} tokens exceed the budget of {width}")
    ids = np.full((len(seqs), width), pad, np.int32)
    for i, s in enumerate(seqs):
        ids[i, : len(s)] = s
    return ids, lengths
