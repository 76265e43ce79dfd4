"""The StreamVLN dialogue: prompts, the chat template, label masking, and the token pieces the agent uses.

Every message is encoded on its own as `<|im_start|>{role}\\n{content}<|im_end|>\\n`
(docs/streamvln_facts.md, "Dialogue template and labels"). The string is split at the special strings (<|im_start|>,
<|im_end|>, <|endoftext|>, <image>, <memory>) and the text between them is tokenised independently, as a transformers
tokenizer does with its added tokens; <image> and <memory> become IMAGE_PLACEHOLDER / MEMORY_PLACEHOLDER.

How a window's pieces concatenate ("train" style, the training token stream; checked by a test):

    encode_window_start(tok, instruction, has_memory, p0)        system turn, first user turn, "<|im_start|>assistant\\n"
  + encode_reply(tok, actions_0)                                 action text ids + "<|im_end|>" + "\\n"
  + encode_turn_prompt(tok, p1)                                  "<|im_start|>user\\n{phrase}.<|im_end|>\\n<|im_start|>assistant\\n"
  + encode_reply(tok, actions_1) + ...                           == encode_window_dialogue(...).input_ids

During inference the model generates the action text and <|im_end|>; the agent then appends "\\n"
(`newline` of `special_ids`) and the next turn prompt, so the cache holds exactly the training stream.

"official_eval" style (docs/streamvln_facts.md, "Quirks of the official code", to reproduce the released numbers): the
window start and each turn prompt end with an empty, closed assistant turn `<|im_start|>assistant\\n<|im_end|>\\n`; the
model then generates a second header `<|im_start|>assistant\\n`, the actions and <|im_end|>, and the next turn prompt
follows the generated <|im_end|> directly, with no "\\n". The memory phrase has no colon
(docs/streamvln_facts.md, "Dialogue template and labels").
"""

from __future__ import annotations

import re
from typing import NamedTuple, Sequence

import numpy as np

from streamvln_jax.text.strings import (
    CONJUNCTIONS,
    INSTRUCTION_PROMPT,
    INSTRUCTION_SLOT,
    MEMORY_PHRASES,
    PROMPT_STYLES,
    SYSTEM_MESSAGE,
)
from streamvln_jax.text.tokenizer import (
    ACTION_STRINGS,
    ENDOFTEXT,
    IM_END,
    IM_START,
    IMAGE_TOKEN,
    MEMORY_TOKEN,
    special_ids,
)

# docs/streamvln_facts.md, "Special tokens"
IGNORE_INDEX = -100
IMAGE_PLACEHOLDER = -200
MEMORY_PLACEHOLDER = -300

_SPECIAL_SPLIT = re.compile("(" + "|".join(re.escape(s) for s in (IM_START, IM_END, ENDOFTEXT, IMAGE_TOKEN, MEMORY_TOKEN)) + ")")
# Strings an instruction must not hold: the template's special tokens and the image/memory placeholders would be
# encoded as tokens, not text (closing the user turn early, or asking for a frame that is not there), and <video>
# is LLaVA's video placeholder.
RESERVED_STRINGS = (IM_START, IM_END, ENDOFTEXT, IMAGE_TOKEN, MEMORY_TOKEN, "<video>")


def check_instruction(instruction: str) -> None:
    """Raises ValueError naming the first reserved string in `instruction` (training skips such an episode,
    inference refuses the instruction)."""
    for reserved in RESERVED_STRINGS:
        if reserved in instruction:
            raise ValueError(f"an instruction must not contain the reserved string {reserved} (a special or "
                             "placeholder token of the model)")


class WindowTokens(NamedTuple):
    input_ids: list[int]  # with IMAGE_PLACEHOLDER / MEMORY_PLACEHOLDER
    labels: list[int]  # unshifted, IGNORE_INDEX where unsupervised


def _check_style(style: str) -> None:
    if style not in MEMORY_PHRASES:
        raise ValueError(f"prompt style must be one of {PROMPT_STYLES}, got {style!r}")


def _special_id(tokenizer, piece: str) -> int:
    if piece == IMAGE_TOKEN:
        return IMAGE_PLACEHOLDER
    if piece == MEMORY_TOKEN:
        return MEMORY_PLACEHOLDER
    return tokenizer.convert_tokens_to_ids(piece)


def encode_text(tokenizer, text: str) -> list[int]:
    """Token ids of `text`, split at the special strings, each text piece tokenised on its own."""
    ids: list[int] = []
    for i, piece in enumerate(_SPECIAL_SPLIT.split(text)):
        if i % 2 == 1:
            ids.append(_special_id(tokenizer, piece))
        elif piece:
            ids.extend(tokenizer.encode(piece, add_special_tokens=False))
    return ids


def encode_message(tokenizer, role: str, content: str) -> list[int]:
    """`<|im_start|>{role}\\n{content}<|im_end|>\\n` as ids, <image>/<memory> as placeholder ids."""
    return encode_text(tokenizer, f"{IM_START}{role}\n{content}{IM_END}\n")


def observation_phrase(phrase_index: int) -> str:
    return CONJUNCTIONS[phrase_index] + IMAGE_TOKEN


def first_user_content(instruction: str, has_memory: bool, phrase_index: int, style: str = "train") -> str:
    """The first user message of a window: instruction prompt [+ memory phrase] + " {phrase}."
    (docs/streamvln_facts.md, "Dialogue template and labels")."""
    _check_style(style)
    check_instruction(instruction)
    content = INSTRUCTION_PROMPT
    if has_memory:
        content += MEMORY_PHRASES[style]  # appended before the instruction replacement, as upstream
    content = content.replace(INSTRUCTION_SLOT, instruction)
    return content + f" {observation_phrase(phrase_index)}."


def turn_user_content(phrase_index: int) -> str:
    """A later turn's whole user message: "{phrase}." (docs/streamvln_facts.md, "Dialogue template and labels")."""
    return f"{observation_phrase(phrase_index)}."


def actions_to_text(actions: Sequence[int]) -> str:
    """Action ids rendered with no separators: [1, 1, 2, 2] -> "↑↑←←", [1, 0] -> "↑STOP"
    (docs/streamvln_facts.md, "Actions")."""
    for a in actions:
        if not 0 <= int(a) < len(ACTION_STRINGS):
            raise ValueError(f"action id {a} is outside 0..3")
    return "".join(ACTION_STRINGS[int(a)] for a in actions)


def encode_actions(tokenizer, actions: Sequence[int]) -> list[int]:
    """Ids of an assistant turn's action text, tokenised as one string (see tokenizer.py for why)."""
    return encode_text(tokenizer, actions_to_text(actions))


def _assistant_header(tokenizer) -> list[int]:
    return encode_text(tokenizer, f"{IM_START}assistant\n")


def _generation_prompt(tokenizer, style: str) -> list[int]:
    if style == "official_eval":
        # docs/streamvln_facts.md, "Quirks of the official code": empty, closed assistant turn
        return encode_message(tokenizer, "assistant", "")
    return _assistant_header(tokenizer)


def encode_window_start(tokenizer, instruction: str, has_memory: bool, phrase_index: int, style: str = "train") -> list[int]:
    """Ids from the system turn through the first user turn and the generation prompt of `style`."""
    ids = encode_message(tokenizer, "system", SYSTEM_MESSAGE)
    ids += encode_message(tokenizer, "user", first_user_content(instruction, has_memory, phrase_index, style))
    return ids + _generation_prompt(tokenizer, style)


def encode_turn_prompt(tokenizer, phrase_index: int, style: str = "train") -> list[int]:
    """A later turn's user message and the generation prompt of `style`."""
    _check_style(style)
    return encode_message(tokenizer, "user", turn_user_content(phrase_index)) + _generation_prompt(tokenizer, style)


def encode_reply(tokenizer, actions: Sequence[int]) -> list[int]:
    """The rest of a training assistant turn after its header: action text, <|im_end|>, "\\n"."""
    ids = special_ids(tokenizer)
    return encode_actions(tokenizer, actions) + [ids.im_end, ids.newline]


def mask_labels(tokenizer, input_ids: Sequence[int], supervised: Sequence[bool], unmask_special_in_user: bool = True) -> list[int]:
    """Labels per docs/streamvln_facts.md, "Dialogue template and labels": supervised positions keep their id; with
    `unmask_special_in_user` (the official behaviour, docs/streamvln_facts.md, "Quirks of the official code") every
    "\\n", <|im_start|> and <|im_end|> is unmasked everywhere."""
    ids = special_ids(tokenizer)
    tokens = np.asarray(input_ids, np.int64)
    keep = np.asarray(supervised, bool)
    if len(keep) != len(tokens):
        raise ValueError(f"{len(tokens)} tokens but {len(keep)} supervision flags")
    if unmask_special_in_user:
        keep = keep | np.isin(tokens, [ids.newline, ids.im_start, ids.im_end])
    keep = keep & (tokens >= 0)  # placeholders are never labels
    return np.where(keep, tokens, IGNORE_INDEX).tolist()


def encode_window_dialogue(
    tokenizer,
    instruction: str,
    turn_actions: Sequence[Sequence[int]],
    has_memory: bool,
    phrase_indices: Sequence[int],
    unmask_special_in_user: bool = True,
    memo: dict | None = None,
) -> WindowTokens:
    """The training sample of one window (train style): system, then user/assistant turns, every message
    encoded on its own; system and user turns unsupervised, assistant turns fully supervised.

    `memo` (a dict the caller keeps across windows) holds the ids of the messages without the instruction: the
    system turn, the later turn prompts and the action replies, a few hundred distinct strings in a whole
    dataset, so that a window tokenises only its first user turn. The ids are the same with or without it."""
    if len(turn_actions) != len(phrase_indices) or not turn_actions:
        raise ValueError(f"need one phrase index per turn, got {len(phrase_indices)} for {len(turn_actions)} turns")
    messages = [("system", SYSTEM_MESSAGE)]
    for k, (actions, phrase) in enumerate(zip(turn_actions, phrase_indices)):
        user = first_user_content(instruction, has_memory, phrase, "train") if k == 0 else turn_user_content(phrase)
        messages += [("user", user), ("assistant", actions_to_text(actions))]
    input_ids: list[int] = []
    supervised: list[bool] = []
    for k, (role, content) in enumerate(messages):
        if memo is None or k == 1:  # messages[1] holds the instruction: not memoised (unbounded)
            piece = encode_message(tokenizer, role, content)
        else:
            piece = memo.get((role, content))
            if piece is None:
                piece = memo[role, content] = encode_message(tokenizer, role, content)
        input_ids += piece
        supervised += [role == "assistant"] * len(piece)
    return WindowTokens(input_ids, mask_labels(tokenizer, input_ids, supervised, unmask_special_in_user))
