"""Window indexing and per-sample construction
(docs/streamvln_facts.md, "Training windows"), expansion and collation."""

import numpy as np
import pytest

from streamvln_jax.data import windows
from streamvln_jax.errors import UserError
from streamvln_jax.text.dialogue import IGNORE_INDEX, IMAGE_PLACEHOLDER, MEMORY_PLACEHOLDER

PAPER = windows.WindowGeometry()  # 32 steps, 4 actions a turn, 8 memory frames


def _reference_window(raw, start, num_frames=32, num_future=4, num_history=8):
    """docs/streamvln_facts.md, "Training windows" restated with the official formulas (numpy aranges)."""
    L = len(raw)
    actions = np.array(list(raw[1:]) + [0])
    time_ids = np.arange(start, min(start + num_frames, L))
    step_ids = np.arange(start, time_ids[-1] + 1, num_future)
    turn_actions = [tuple(actions[i : i + num_future].tolist()) for i in step_ids]
    history = np.arange(0, start, max(start // num_history, 1)) if time_ids[0] != 0 else np.arange(0)
    return tuple(history.tolist()), tuple(step_ids.tolist()), tuple(turn_actions)


def _reference_starts(L, num_frames=32):
    if L < 4:
        return []
    return [n * num_frames for n in range(L // num_frames + 1) if n * num_frames != L]


def test_window_starts_edges():
    assert windows.window_starts(3, 32) == []  # < 4 raw actions: skipped
    assert windows.window_starts(4, 32) == [0]
    assert windows.window_starts(32, 32) == [0]  # L = 32k: no empty window at 32
    assert windows.window_starts(96, 32) == [0, 32, 64]
    assert windows.window_starts(97, 32) == [0, 32, 64, 96]  # the 1-step tail window is kept
    for L in range(0, 300):
        assert windows.window_starts(L, 32) == _reference_starts(L)


def test_tail_window_keeps_stop():
    raw = [-1] + [1] * 96  # L = 97
    plan = windows.plan_window(raw, 96, PAPER)
    assert plan.turn_frames == (96,)
    assert plan.turn_actions == ((0,),)  # the appended STOP
    assert plan.memory_frames == tuple(range(0, 96, 12))


def test_last_window_at_32k_edge_ends_with_stop():
    raw = [-1] + [3] * 95  # L = 96: windows 0, 32, 64; the last holds 8 full turns
    plan = windows.plan_window(raw, 64, PAPER)
    assert len(plan.turn_frames) == 8
    assert plan.turn_actions[-1] == (3, 3, 3, 0)


@pytest.mark.parametrize("w", [1, 2, 3, 5, 15])
def test_memory_indices_are_uniform_over_the_whole_past(w):
    raw = [-1] + [1] * 499
    plan = windows.plan_window(raw, 32 * w, PAPER)
    assert plan.memory_frames == tuple(range(0, 32 * w, 4 * w))  # {0, 4w, ..., 28w}
    assert len(plan.memory_frames) == 8
    assert plan.frames[:8] == plan.memory_frames  # docs/streamvln_facts.md, "Quirks of the official code": memory first


def test_plan_matches_official_formulas():
    rng = np.random.default_rng(1)
    for _ in range(60):
        L = int(rng.integers(4, 300))
        raw = [-1] + rng.integers(0, 4, L - 1).tolist()
        for start in windows.window_starts(L, 32):
            plan = windows.plan_window(raw, start, PAPER)
            assert (plan.memory_frames, plan.turn_frames, plan.turn_actions) == _reference_window(raw, start)


def test_window_specs_cover_every_instruction():
    specs = windows.window_specs([[-1] * 40, [-1] * 3, [-1] * 10], [2, 1, 1], 32)
    assert specs == [(0, 0, 0), (0, 0, 32), (0, 1, 0), (0, 1, 32), (2, 0, 0)]


def test_geometry_is_checked():
    with pytest.raises(UserError, match="memory_frames"):
        windows.WindowGeometry(num_frames=12, actions_per_turn=4, memory_frames=8)
    with pytest.raises(UserError, match="max_frames_per_sample"):
        windows.WindowGeometry(max_frames=12)


def test_expand_placeholders_against_reference():
    ids = [5, MEMORY_PLACEHOLDER, 6, IMAGE_PLACEHOLDER, 7, IMAGE_PLACEHOLDER]
    labels = [IGNORE_INDEX, IGNORE_INDEX, 6, IGNORE_INDEX, 7, IGNORE_INDEX]
    out = windows.expand_placeholders(ids, labels, num_memory=2, num_images=2, tokens_per_frame=3, pad_id=0)
    assert out.input_ids.tolist() == [5] + [0] * 6 + [6] + [0] * 3 + [7] + [0] * 3
    assert out.labels.tolist() == [IGNORE_INDEX] * 7 + [6] + [IGNORE_INDEX] * 3 + [7] + [IGNORE_INDEX] * 3
    assert out.visual_index.tolist() == [-1, 0, 1, 2, 3, 4, 5, -1, 6, 7, 8, -1, 9, 10, 11]
    assert len(out.input_ids) == windows.expanded_length(6, 2, 2, 3)
    with pytest.raises(ValueError, match="placeholders"):
        windows.expand_placeholders(ids, labels, num_memory=0, num_images=2, tokens_per_frame=3, pad_id=0)


def _sample(n, frames, start=0):
    return {
        "input_ids": np.arange(n, dtype=np.int32) + 10,
        "labels": np.full(n, 3, np.int32),
        "visual_index": np.full(n, -1, np.int32),
        "frames": np.full((frames, 8, 8, 3), frames, np.uint8),
        "frame_roles": np.full(frames, windows.ROLE_VIDEO, np.int8),
        "sample_id": np.array([1, 0, start], np.int32),
        "source": 1,
    }


def test_collate_pads_to_the_smallest_fitting_bucket():
    batch = windows.collate([_sample(20, 2), _sample(70, 5)], buckets=(32, 64, 128), max_frames=6, image_size=8, pad_id=1)
    assert batch["input_ids"].shape == (2, 128) and batch["frames"].shape == (2, 6, 8, 8, 3)
    assert batch["input_ids"][0, 20:].tolist() == [1] * 108
    assert batch["labels"][0, 20:].tolist() == [IGNORE_INDEX] * 108
    assert batch["attention_mask"].sum(axis=1).tolist() == [20, 70]
    assert batch["frame_mask"].tolist() == [[True] * 2 + [False] * 4, [True] * 5 + [False]]
    assert not batch["frames"][0, 2:].any()
    assert windows.collate([_sample(20, 2)], (32, 64), 6, 8, 1)["input_ids"].shape == (1, 32)
    with pytest.raises(ValueError, match="largest bucket"):
        windows.collate([_sample(65, 2)], (32, 64), 6, 8, 1)


def test_collate_picks_the_smallest_frame_slot_bucket_and_keeps_roles_and_sources():
    small = windows.collate([_sample(20, 2), _sample(30, 5)], (32,), (6, 32), 8, 1)
    assert small["frames"].shape == (2, 6, 8, 8, 3) and small["source"].tolist() == [1, 1]
    assert small["frame_roles"].tolist() == [[2, 2, -1, -1, -1, -1], [2] * 5 + [-1]]
    assert windows.collate([_sample(20, 7)], (32,), (6, 32), 8, 1)["frames"].shape == (1, 32, 8, 8, 3)
    with pytest.raises(ValueError, match="frame slots"):
        windows.collate([_sample(20, 33)], (32,), (6, 32), 8, 1)
