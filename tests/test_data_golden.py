"""GOLDEN test of one window, checked by hand against
docs/streamvln_facts.md, "Dialogue template and labels", "Training windows".

Episode (raw, as stored): actions = [-1, 1,1,2,2, 3,1,1,1, 2,3,1,1, 1], L = 14 frames 001..014.jpg.
Geometry: 8-step windows, 4 actions a turn (2 turns), 4 memory frames, 4 tokens per frame.
Shifted actions (drop the dummy, append STOP): [1,1,2,2, 3,1,1,1, 2,3,1,1, 1,0].
Windows: L // 8 = 1 -> starts 0 and 8 (8 != 14). The window at start 8 covers steps 8..13:
  turn 0: frame 8,  actions [8:12]  = 2,3,1,1 -> "←→↑↑"
  turn 1: frame 12, actions [12:14] = 1,0     -> "↑STOP"   (final partial turn, STOP kept)
  memory (start > 0): arange(0, 8, 8 // 4) = frames 0, 2, 4, 6
Frame slots (history first; docs/streamvln_facts.md, "Quirks of the official code"):
[0, 2, 4, 6, 8, 12] -> files 001, 003, 005, 007, 009, 013.jpg.
Visual slots: <memory> -> rows 0..15 (4 frames x 4 tokens); 1st <image> -> frame slot 4, rows 16..19;
2nd <image> -> frame slot 5, rows 20..23.
"""

import numpy as np
from PIL import Image
from data_helpers import solid_frames, small_frame_config, tiny_tokenizer

from streamvln_jax.data import pipeline, trajectories, windows
from streamvln_jax.data.image import preprocess_rgb
from streamvln_jax.text.dialogue import IGNORE_INDEX, IMAGE_PLACEHOLDER, MEMORY_PLACEHOLDER
from streamvln_jax.text.tokenizer import action_token_ids, special_ids

RAW_ACTIONS = [-1, 1, 1, 2, 2, 3, 1, 1, 1, 2, 3, 1, 1, 1]
INSTRUCTION = "Go past the red chair and stop at the door."
FIRST_USER_TEXT = (
    "You are an autonomous navigation assistant. Your task is to Go past the red chair and stop at the door. "
    "Devise an action sequence to follow the instruction using the four actions: TURN LEFT (←) or TURN RIGHT (→) "
    "by 15 degrees, MOVE FORWARD (↑) by 25 centimeters, or STOP. These are your historical observations: "
)
TPF = 4
S, T, I = "supervised", "unmasked special", "ignored"  # label kinds


def _expected_pieces(tok):
    """(ids, label kind) pieces of the whole window, spelled out by hand. Phrase indices: turn 0 uses
    conjunction 1 ("in front of you is "), turn 1 conjunction 0 ("you can see ")."""
    sp = special_ids(tok)
    stop, up, left, right = action_token_ids(tok)
    enc = lambda s: tok.encode(s, add_special_tokens=False)  # noqa: E731
    start, end, nl = [sp.im_start], [sp.im_end], [sp.newline]
    return [
        # system turn: ignored except <|im_start|>, "\n", <|im_end|>
        # (docs/streamvln_facts.md, "Dialogue template and labels", unmasked everywhere)
        (start, T), (enc("system"), I), (nl, T), (enc("You are a helpful assistant."), I), (end, T), (nl, T),
        # first user turn: instruction prompt + memory phrase (with colon) + observation phrase
        (start, T), (enc("user"), I), (nl, T), (enc(FIRST_USER_TEXT), I), ([MEMORY_PLACEHOLDER], I),
        (enc(". in front of you is "), I), ([IMAGE_PLACEHOLDER], I), (enc("."), I), (end, T), (nl, T),
        # assistant turn 0: fully supervised
        (start, S), (enc("assistant"), S), (nl, S), ([left, right, up, up], S), (end, S), (nl, S),
        # user turn 1
        (start, T), (enc("user"), I), (nl, T), (enc("you can see "), I), ([IMAGE_PLACEHOLDER], I), (enc("."), I),
        (end, T), (nl, T),
        # assistant turn 1: the final partial turn with STOP
        (start, S), (enc("assistant"), S), (nl, S), ([up, stop], S), (end, S), (nl, S),
    ]


def _write_episode(root):
    frames = solid_frames(len(RAW_ACTIONS), height=48, width=64, seed=3)
    record = trajectories.write_episode(str(root), 7, "images/scene_R2R_000007", frames, RAW_ACTIONS, [INSTRUCTION])
    trajectories.write_annotations(str(root), [record])
    return frames


def _builder(root, unmask=True):
    cfg = small_frame_config(f"data.unmask_special_in_user={unmask}")
    data = trajectories.load_trajectories([str(root)])
    return pipeline.WindowBuilder(
        data.episodes, tiny_tokenizer(), pipeline.geometry_from_config(cfg), max_tokens=512, unmask_special_in_user=unmask
    ), cfg


def test_golden_window_plan():
    geometry = windows.WindowGeometry(num_frames=8, actions_per_turn=4, memory_frames=4, tokens_per_frame=TPF, max_frames=6, image_size=56)
    assert windows.window_starts(len(RAW_ACTIONS), 8) == [0, 8]
    plan = windows.plan_window(RAW_ACTIONS, 8, geometry)
    assert plan.turn_frames == (8, 12)
    assert plan.turn_actions == ((2, 3, 1, 1), (1, 0))
    assert plan.memory_frames == (0, 2, 4, 6)
    assert plan.frames == (0, 2, 4, 6, 8, 12)


def test_golden_window_tokens_labels_and_placeholder_map(tmp_path):
    _write_episode(tmp_path)
    builder, cfg = _builder(tmp_path)
    assert cfg.model.tokens_per_frame == TPF
    tok = tiny_tokenizer()
    expanded, plan = builder.tokens(windows.WindowSpec(0, 0, 8), [1, 0])

    pieces = _expected_pieces(tok)
    want_ids = [t for ids, _ in pieces for t in ids]
    want_labels = [t if kind != I else IGNORE_INDEX for ids, kind in pieces for t in ids]
    # Expand by hand: memory -> 16 slots (rows 0..15), images -> 4 slots each (rows 16..19, 20..23).
    pad = special_ids(tok).pad
    exp_ids, exp_labels, exp_visual, image_k = [], [], [], 0
    for t, lab in zip(want_ids, want_labels):
        if t == MEMORY_PLACEHOLDER:
            rows = list(range(0, 16))
        elif t == IMAGE_PLACEHOLDER:
            rows = [list(range(16, 20)), list(range(20, 24))][image_k]
            image_k += 1
        else:
            exp_ids.append(t), exp_labels.append(lab), exp_visual.append(-1)
            continue
        exp_ids += [pad] * len(rows)
        exp_labels += [IGNORE_INDEX] * len(rows)
        exp_visual += rows

    assert expanded.input_ids.tolist() == exp_ids
    assert expanded.labels.tolist() == exp_labels
    assert expanded.visual_index.tolist() == exp_visual
    # The readable form of the supervised text: the two assistant turns plus the unmasked specials.
    supervised = [t for t in expanded.labels.tolist() if t != IGNORE_INDEX]
    assert tok.decode(supervised) == (
        "<|im_start|>\n<|im_end|>\n" "<|im_start|>\n<|im_end|>\n" "<|im_start|>assistant\n←→↑↑<|im_end|>\n"
        "<|im_start|>\n<|im_end|>\n" "<|im_start|>assistant\n↑STOP<|im_end|>\n"
    )


def test_golden_window_without_special_unmasking(tmp_path):
    _write_episode(tmp_path)
    builder, _ = _builder(tmp_path, unmask=False)
    expanded, _ = builder.tokens(windows.WindowSpec(0, 0, 8), [1, 0])
    supervised = [t for t in expanded.labels.tolist() if t != IGNORE_INDEX]
    assert tiny_tokenizer().decode(supervised) == "<|im_start|>assistant\n←→↑↑<|im_end|>\n<|im_start|>assistant\n↑STOP<|im_end|>\n"


def test_golden_window_frames_and_batch(tmp_path):
    _write_episode(tmp_path)
    builder, cfg = _builder(tmp_path)
    sample = {**builder(np.array([0, 0, 8]), np.random.default_rng(0)), "source": 0}  # mixture.MixtureBuilder adds it
    assert sample["frame_roles"].tolist() == [windows.ROLE_MEMORY] * 4 + [windows.ROLE_CURRENT] * 2
    files = ["001", "003", "005", "007", "009", "013"]
    want = np.stack([preprocess_rgb(Image.open(tmp_path / "images/scene_R2R_000007/rgb" / f"{f}.jpg"), 56) for f in files])
    np.testing.assert_array_equal(sample["frames"], want)
    batch = windows.collate([sample], cfg.data.length_buckets, 6, 56, special_ids(tiny_tokenizer()).pad)
    n = len(sample["input_ids"])
    assert batch["input_ids"].shape == (1, 256) and n <= 256  # smallest bucket that fits
    assert batch["attention_mask"][0].tolist() == [True] * n + [False] * (256 - n)
    assert batch["positions"][0, :n].tolist() == list(range(n)) and not batch["positions"][0, n:].any()
    assert batch["frame_mask"][0].tolist() == [True] * 6
    assert batch["sample_ids"][0].tolist() == [0, 0, 8]
    # The visual slots point at the right frames: row r belongs to frame slot r // 4.
    vis = batch["visual_index"][0]
    assert sorted(set((vis[vis >= 0] // TPF).tolist())) == [0, 1, 2, 3, 4, 5]
