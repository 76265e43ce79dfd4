"""A navigation window built by the pipeline (memoised shared messages, vectorised labels and placeholder expansion,
frames decoded without copies) equals the same window built plainly here: every message tokenised, labels masked
and placeholders expanded token by token, each frame opened, converted and resized with PIL as inference does."""

import numpy as np
import pytest
from data_helpers import INSTRUCTIONS, small_frame_config, tiny_tokenizer
from PIL import Image

from streamvln_jax.data import pipeline, trajectories, video, windows
from streamvln_jax.data.image import augment_frame, preprocess_rgb
from streamvln_jax.text import dialogue
from streamvln_jax.text.strings import SYSTEM_MESSAGE
from streamvln_jax.testing import camera_like
from streamvln_jax.text.tokenizer import special_ids

LENGTH = 20  # 8-step windows at 0, 8 and 16; the last two have memory frames


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("traj"))
    rng = np.random.default_rng(0)
    # 4:3 camera-sized frames with detail, so the resize to 56 px really filters
    frames = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(LENGTH)]
    actions = [-1] + rng.integers(0, 4, LENGTH - 1).tolist()
    record = trajectories.write_episode(root, 0, "images/scene_R2R_000000", frames, actions, INSTRUCTIONS[:2])
    trajectories.write_annotations(root, [record])
    return trajectories.load_trajectories([root]).episodes


def plain_window(episode, spec, geometry, tokenizer, phrases, unmask: bool) -> dict:
    plan = windows.plan_window(episode.actions, spec.start, geometry)
    messages = [("system", SYSTEM_MESSAGE)]
    for k, (actions, phrase) in enumerate(zip(plan.turn_actions, phrases)):
        user = (dialogue.first_user_content(episode.instructions[spec.instruction], bool(plan.memory_frames), phrase)
                if k == 0 else dialogue.turn_user_content(phrase))
        messages += [("user", user), ("assistant", dialogue.actions_to_text(actions))]
    ids, supervised = [], []
    for role, content in messages:
        piece = dialogue.encode_message(tokenizer, role, content)
        ids += piece
        supervised += [role == "assistant"] * len(piece)
    special = special_ids(tokenizer)
    unmasked = {special.newline, special.im_start, special.im_end} if unmask else set()
    labels = [t if (s or t in unmasked) and t >= 0 else dialogue.IGNORE_INDEX for t, s in zip(ids, supervised)]
    tpf, memory = geometry.tokens_per_frame, len(plan.memory_frames)
    out = {"input_ids": [], "labels": [], "visual_index": []}
    image_k = 0
    for token, label in zip(ids, labels):
        if token == dialogue.IMAGE_PLACEHOLDER:
            rows = list(range((memory + image_k) * tpf, (memory + image_k + 1) * tpf))
            image_k += 1
        elif token == dialogue.MEMORY_PLACEHOLDER:
            rows = list(range(memory * tpf))
        else:
            out["input_ids"].append(token)
            out["labels"].append(label)
            out["visual_index"].append(-1)
            continue
        out["input_ids"] += [special.pad] * len(rows)
        out["labels"] += [dialogue.IGNORE_INDEX] * len(rows)
        out["visual_index"] += rows
    size = geometry.image_size
    out["frames"] = np.stack([np.asarray(Image.open(episode.frame_paths[t]).convert("RGB").resize(
        (size, size), Image.BICUBIC)) for t in plan.frames])
    return out


@pytest.mark.parametrize("unmask", [True, False])
def test_pipeline_windows_equal_the_plain_construction(episodes, unmask):
    config = small_frame_config("data.augment=false", f"data.unmask_special_in_user={str(unmask).lower()}")
    tokenizer = tiny_tokenizer()
    source = pipeline.navigation_source(config, tokenizer, "nav", [episodes[0].folder])
    geometry = source.build.geometry
    assert {int(s[2]) for s in source.specs} == {0, 8, 16}
    for repeat in range(2):  # the second pass reads every shared message from the memo
        for k, element in enumerate(source.specs):
            spec = windows.WindowSpec(*map(int, element))
            turns = len(windows.plan_window(episodes[0].actions, spec.start, geometry).turn_frames)
            phrases = np.random.default_rng([repeat, k]).integers(0, len(dialogue.CONJUNCTIONS), turns).tolist()
            built = source(element, np.random.default_rng([repeat, k]))
            want = plain_window(episodes[0], spec, geometry, tokenizer, phrases, unmask)
            for key, value in want.items():
                np.testing.assert_array_equal(built[key], value, err_msg=f"{key} of window {tuple(element)}")
    assert source.build.message_ids  # the memo was used


def test_ffmpeg_frames_differ_from_inference_about_as_much_as_the_jpeg_already_does(tmp_path):
    """640x480 frames written as collection writes them; at 384 px, against preprocess_rgb of the raw frame (what
    the agent sees at inference): (a) the PIL path, (b) the FFmpeg path, (c) FFmpeg against PIL. Recorded on 8
    frames: (a) 2.61 / 20, (b) 3.35 / 28, (c) 2.12 / 18 levels mean / max (tools/bench_data.py prints the same for
    16 frames and for GridWorld-CE renders)."""
    rng = np.random.default_rng(0)
    raw = [camera_like(rng) for _ in range(8)]
    record = trajectories.write_episode(str(tmp_path), 0, "images/cam_R2R_000000", raw, [-1] + [1] * 7, ["x"])
    paths = trajectories.list_frames(str(tmp_path / record["video"] / "rgb"), ".jpg")
    diffs = {"a": [], "b": [], "c": []}
    for frame, path in zip(raw, paths):
        inference = preprocess_rgb(frame, 384).astype(int)
        pil = preprocess_rgb(trajectories.load_frame(path), 384).astype(int)
        ffmpeg = video.decode_image(path, 384).astype(int)
        for key, (x, y) in zip(diffs, ((pil, inference), (ffmpeg, inference), (ffmpeg, pil))):
            diffs[key].append(np.abs(x - y))
    mean = {k: float(np.mean(d)) for k, d in diffs.items()}
    peak = {k: int(np.max(d)) for k, d in diffs.items()}
    assert 2.0 < mean["a"] < 3.2  # the JPEG error every training frame has
    assert mean["b"] < mean["a"] + 1.0 and peak["b"] <= peak["a"] + 10
    assert mean["c"] < mean["a"] and peak["c"] <= 24  # the decoders differ by less than the JPEG error


def test_frame_decoder_ffmpeg_windows_carry_ffmpeg_frames_and_augment_the_full_size_frame(episodes):
    """data.frame_decoder=ffmpeg: every frame is video.decode_image's; augmented, it is FFmpeg's full-size decode,
    augmented, then PIL-resized (data.frame_decoder=pil windows are the plain PIL construction, tested above)."""
    tokenizer = tiny_tokenizer()
    for augment in (False, True):
        config = small_frame_config("data.frame_decoder=ffmpeg", f"data.augment={str(augment).lower()}")
        source = pipeline.navigation_source(config, tokenizer, "nav", [episodes[0].folder])
        geometry = source.build.geometry
        for k, element in enumerate(source.specs):
            plan = windows.plan_window(episodes[0].actions, int(element[2]), geometry)
            built = source(element, np.random.default_rng(k))
            rng = np.random.default_rng(k)
            rng.integers(0, len(dialogue.CONJUNCTIONS), size=len(plan.turn_frames))  # the window's phrases
            paths = [episodes[0].frame_paths[t] for t in plan.frames]
            if augment:
                want = [preprocess_rgb(augment_frame(video.decode_image(p), rng), geometry.image_size) for p in paths]
            else:
                want = [video.decode_image(p, geometry.image_size) for p in paths]
            np.testing.assert_array_equal(built["frames"], np.stack(want), err_msg=f"window {tuple(element)}")
