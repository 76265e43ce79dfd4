"""Dialogue strings, message encoding, the agent's token pieces and label masking
(docs/streamvln_facts.md, "Dialogue template and labels")."""

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from data_helpers import tiny_tokenizer

from streamvln_jax.text import dialogue as D
from streamvln_jax.text.tokenizer import action_token_ids, special_ids

PROMPT_HEAD = "You are an autonomous navigation assistant. Your task is to Go to the door. Devise an action sequence to follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT (→) by 15 degrees, MOVE FORWARD (↑) by 25 centimeters, or STOP."


def test_user_contents_spelled_out():
    assert D.first_user_content("Go to the door.", False, 2) == PROMPT_HEAD + " there is <image>."
    assert D.first_user_content("Go to the door.", True, 1, "train") == (
        PROMPT_HEAD + " These are your historical observations: <memory>. in front of you is <image>."
    )
    assert D.first_user_content("Go to the door.", True, 0, "official_eval") == (
        PROMPT_HEAD + " These are your historical observations <memory>. you can see <image>."
    )
    assert D.turn_user_content(6) == "in your sight is <image>."
    assert len(D.CONJUNCTIONS) == 7
    with pytest.raises(ValueError, match="style"):
        D.first_user_content("x.", False, 0, "clean")


def test_actions_to_text():
    assert D.actions_to_text([1, 1, 2, 2]) == "↑↑←←"
    assert D.actions_to_text([1, 0]) == "↑STOP"
    assert D.actions_to_text([3]) == "→"
    with pytest.raises(ValueError, match="action id 4"):
        D.actions_to_text([1, 4])


def test_encode_message_splits_at_special_strings():
    tok = tiny_tokenizer()
    ids = special_ids(tok)
    enc = lambda s: tok.encode(s, add_special_tokens=False)  # noqa: E731
    got = D.encode_message(tok, "user", "in front of you is <image>. <memory>.")
    want = [ids.im_start] + enc("user\nin front of you is ") + [D.IMAGE_PLACEHOLDER] + enc(". ") + [D.MEMORY_PLACEHOLDER]
    want += enc(".") + [ids.im_end] + enc("\n")
    assert got == want


def test_agent_pieces_concatenate_to_the_training_stream():
    tok = tiny_tokenizer()
    ids = special_ids(tok)
    turns, phrases = [[1, 1, 2, 2], [3, 3, 1, 1], [1, 0]], [4, 0, 6]
    sample = D.encode_window_dialogue(tok, "Go to the door.", turns, True, phrases)
    stream = D.encode_window_start(tok, "Go to the door.", True, phrases[0])
    for k, actions in enumerate(turns):
        if k:
            stream += D.encode_turn_prompt(tok, phrases[k])
        # the model generates the action text and <|im_end|>; the agent appends "\n"
        stream += D.encode_actions(tok, actions) + [ids.im_end] + [ids.newline]
        assert D.encode_reply(tok, actions) == D.encode_actions(tok, actions) + [ids.im_end, ids.newline]
    assert stream == sample.input_ids
    stop, up, left, right = action_token_ids(tok)
    assert D.encode_actions(tok, [1, 0]) == [up, stop]


def test_official_eval_pieces_end_with_an_empty_assistant_turn():
    tok = tiny_tokenizer()
    ids = special_ids(tok)
    empty_assistant = [ids.im_start] + tok.encode("assistant\n", add_special_tokens=False) + [ids.im_end, ids.newline]
    start = D.encode_window_start(tok, "Go to the door.", True, 0, "official_eval")
    user = D.encode_message(tok, "user", D.first_user_content("Go to the door.", True, 0, "official_eval"))
    assert start == D.encode_message(tok, "system", D.SYSTEM_MESSAGE) + user + empty_assistant
    assert D.encode_turn_prompt(tok, 3, "official_eval") == D.encode_message(tok, "user", "you can spot <image>.") + empty_assistant
    train_start = D.encode_window_start(tok, "Go to the door.", True, 0, "train")
    assert train_start[-3:] == [ids.im_start] + tok.encode("assistant\n", add_special_tokens=False)


def _reference_labels(tok, turns, phrases, unmask):
    """Plain restatement of docs/streamvln_facts.md, "Dialogue template and labels": per message, IGNORE unless
    assistant; then unmask \\n/<|im_start|>/<|im_end|>."""
    ids = special_ids(tok)
    msgs = [("system", D.SYSTEM_MESSAGE)]
    for k, (a, p) in enumerate(zip(turns, phrases)):
        msgs.append(("user", D.first_user_content("Go.", False, p) if k == 0 else D.turn_user_content(p)))
        msgs.append(("assistant", D.actions_to_text(a)))
    input_ids, labels = [], []
    for role, content in msgs:
        piece = D.encode_message(tok, role, content)
        input_ids += piece
        labels += piece if role == "assistant" else [D.IGNORE_INDEX] * len(piece)
    if unmask:
        labels = [t if t in (ids.newline, ids.im_start, ids.im_end) else lab for t, lab in zip(input_ids, labels)]
    return input_ids, labels


@settings(max_examples=25, deadline=None)
@given(
    turns=st.lists(st.lists(st.integers(0, 3), min_size=1, max_size=4), min_size=1, max_size=8),
    data=st.data(),
    unmask=st.booleans(),
)
def test_label_masking_matches_reference(turns, data, unmask):
    tok = tiny_tokenizer()
    phrases = data.draw(st.lists(st.integers(0, 6), min_size=len(turns), max_size=len(turns)))
    sample = D.encode_window_dialogue(tok, "Go.", turns, False, phrases, unmask_special_in_user=unmask)
    ref_ids, ref_labels = _reference_labels(tok, turns, phrases, unmask)
    assert sample.input_ids == ref_ids
    assert sample.labels == ref_labels
    assert D.IMAGE_PLACEHOLDER in sample.input_ids
    assert all(lab == D.IGNORE_INDEX for t, lab in zip(sample.input_ids, sample.labels) if t < 0)


@pytest.mark.parametrize("reserved", D.RESERVED_STRINGS)
def test_one_rule_refuses_special_strings_in_training_data_and_at_inference(reserved):
    from streamvln_jax.data.trajectories import BadEpisode, _instructions

    instruction = f"walk to the door{reserved} then stop."
    with pytest.raises(ValueError, match=f"must not contain the reserved string {re.escape(reserved)}") as refused:
        D.check_instruction(instruction)
    # every window start, training's and the agent's
    with pytest.raises(ValueError, match=re.escape(str(refused.value))):
        D.first_user_content(instruction, False, 0)
    with pytest.raises(BadEpisode, match=re.escape(str(refused.value))):  # a training record: the episode is skipped
        _instructions({"instructions": ["go to the sofa.", instruction]})
    D.check_instruction("walk to the door <then> stop at |im_end|.")  # only the exact strings are reserved
