"""Co-training sources read from files written by real tools (PyAV mp4, PIL jpg, JSON / jsonl in the releases'
field names), the selection specs, bad data, and the mixture orders through the grain pipeline."""

import collections
import json
import logging
import os

import numpy as np
import pytest
from PIL import Image
from cotrain_helpers import QA_FRAMES, VIDEO_FRAMES, mixture_overrides
from data_helpers import small_frame_config, tiny_tokenizer, write_flat_colour_dataset

from streamvln_jax.config import AnnotationConfig, SourceConfig
from streamvln_jax.data import pipeline, selection, sources, video, windows
from streamvln_jax.errors import UserError
from streamvln_jax.text.dialogue import IGNORE_INDEX, IMAGE_PLACEHOLDER

TPF = 4  # visual tokens per frame of data_helpers' 56 px tiny config


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("cotrain"))
    nav = os.path.join(root, "nav")
    write_flat_colour_dataset(nav, [9, 17, 12, 20, 8, 5], instructions_per_episode=2)
    return root, nav, mixture_overrides(root, nav)


def _source(files, kind, **fields):
    """One source of the fixture's files (as cotrain_helpers wrote them)."""
    root = files[0]
    path, media = {"llava_video": ("0_30_s_academic_oe_v0_1_qa_processed.json", "LLaVA-Video-178K"),
                   "scanqa": ("ScanNet/scanqa_annotations.json", "ScanNet"),
                   "mmc4": ("MMC4-core", "MMC4-core/images")}[kind]
    path, media = os.path.join(root, path), os.path.join(root, media)
    cfg = SourceConfig(name=kind, kind=kind, media=media, num_frames=QA_FRAMES,
                       annotations=(AnnotationConfig(path=path, **fields),))
    return pipeline.conversation_source(small_frame_config(), tiny_tokenizer(), cfg, seed=0)


def _mean_grey(frames):
    return frames.reshape(len(frames), -1).mean(axis=1)


def test_video_frames_are_the_uniform_linspace_frames_and_match_the_full_size_path(files):
    path = os.path.join(files[0], "LLaVA-Video-178K/0_30_s_academic_v0_1/academic_source/NextQA/0000.mp4")
    clip, full = video.decode_uniform(path, 8, 56), video.decode_uniform_full(path, 8, 56)
    want = np.linspace(0, VIDEO_FRAMES - 1, 8).astype(int)
    np.testing.assert_allclose(_mean_grey(clip.frames), 5 * want, atol=3)  # H.264 keeps flat greys within 3
    np.testing.assert_allclose(clip.times, want / 10) and np.testing.assert_allclose(clip.duration, 4.0)
    # FFmpeg's bicubic straight from YUV against RGB + PIL bicubic: flat frames agree within 2 levels
    assert np.abs(clip.frames.astype(int) - full.frames).max() <= 2


def test_a_video_qa_sample_has_the_time_instruction_and_supervises_the_answers(files):
    src = _source(files, "llava_video")
    assert src.read_skipped == {"missing video": 1, "placeholder count": 1}
    sample = src(src.specs[0], np.random.default_rng(0))
    tok = tiny_tokenizer()
    text = tok.decode([t for t in sample["input_ids"] if t >= 0])
    times = ",".join(f"{t:.2f}s" for t in np.linspace(0, VIDEO_FRAMES - 1, QA_FRAMES).astype(int) / 10)
    assert (f"The video lasts for 4.00 seconds, and {QA_FRAMES} frames are uniformly sampled from it. These frames "
            f"are located at {times}.Please answer the following questions related to this video.\n"
            "What colour is the wall?") in text
    supervised = tok.decode([t for t in sample["labels"] if t != IGNORE_INDEX])
    assert "Grey." in supervised and "No." in supervised and "wall" not in supervised
    assert (sample["visual_index"] >= 0).sum() == QA_FRAMES * TPF and len(sample["frames"]) == QA_FRAMES
    assert sample["frame_roles"].tolist() == [windows.ROLE_VIDEO] * QA_FRAMES
    corrupt = next(i for i, it in enumerate(src.items) if "corrupt" in it.name)
    assert src(src.specs[corrupt], np.random.default_rng(0))[sources.SKIPPED] == "unreadable video"


def test_scene_frames_keep_every_tenth_jpg_then_a_fixed_stride_and_image_reads_as_the_video(files):
    src = _source(files, "scanqa")
    assert src.read_skipped == {"missing frames": 1} and len(src.items) == 6
    for item in src.items[:2]:  # <video> and a lone <image>: both the whole clip
        sample = src(np.array([src.items.index(item), 0, 0]), np.random.default_rng(0))
        # 95 jpgs -> frames 0, 10, ..., 90 (10 kept) -> stride 10 // 4 = 2 -> kept[0, 2, 4, 6]
        np.testing.assert_allclose(_mean_grey(sample["frames"]), [0, 20, 40, 60], atol=2)
        assert (sample["input_ids"] == IMAGE_PLACEHOLDER).sum() == 0
        assert len(set(sample["visual_index"][sample["visual_index"] >= 0] // TPF)) == QA_FRAMES
    few = sources.scene_frames(os.path.dirname(src.items[0].frame_paths[0]), 16)  # 10 kept < 16: repeated
    assert [int(os.path.basename(p)[:-4]) for p in few] == [10 * (k * 10 // 16) for k in range(16)]


def test_scene_jpgs_through_ffmpeg_stay_within_two_levels_of_pil_bicubic(tmp_path):
    """FFmpeg's bicubic scaler from the JPEG's YUV against PIL's decode + bicubic (image.preprocess_rgb) on a
    textured 640x480 JPEG: mean absolute difference below 2.5 levels (measured 1.99)."""
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 256, (17, 22, 3)).astype(np.uint8)
    smooth = np.asarray(Image.fromarray(coarse).resize((640, 480), Image.BICUBIC), np.int16)
    Image.fromarray(np.clip(smooth + rng.integers(-12, 13, smooth.shape), 0, 255).astype(np.uint8)).save(
        tmp_path / "0.jpg", quality=90)
    ours, pil = video.decode_image(str(tmp_path / "0.jpg"), 384), sources.load_image(str(tmp_path / "0.jpg"), 384)
    assert ours.shape == pil.shape == (384, 384, 3) and np.abs(ours.astype(int) - pil).mean() < 2.5


def test_mmc4_documents_order_images_by_sentence_and_supervise_the_text_after_each(files):
    src = _source(files, "mmc4")
    assert src.read_skipped == {"no images": 1}
    doc = next(it for it in src.items if it.name.endswith("url=https://example.com/0"))
    assert [os.path.basename(p) for p in doc.image_paths] == ["img1.jpg", "img0.jpg"]  # matched 0, then 2
    assert doc.turns == (("user", "<image>."), ("assistant", "Sentence 0 of doc 0. Sentence 1 of doc 0. "),
                         ("user", "<image>."), ("assistant", "Sentence 2 of doc 0. Sentence 3 of doc 0. "))
    sample = src(np.array([src.items.index(doc), 0, 0]), np.random.default_rng(0))
    assert sample["frame_roles"].tolist() == [windows.ROLE_IMAGE] * 2
    np.testing.assert_allclose(_mean_grey(sample["frames"]), [30, 10], atol=2)
    broken = next(i for i, it in enumerate(src.items) if "broken" in it.image_paths[0])
    assert src(src.specs[broken], np.random.default_rng(0))[sources.SKIPPED] == "unreadable image"
    assert sources.document_turns(["a <image> b. ", "c. "], [1])[0] == ("user", "a <IMAGE> b. <image>.")


def test_selection_specs_are_deterministic_numeric_and_the_same_for_every_seed_holder(files):
    items = list(range(10))
    assert selection.select(items, "first:3", 0, "s") == [0, 1, 2]
    assert selection.select(items, "end:3", 0, "s") == [7, 8, 9]
    assert selection.select(items, "first:25%", 0, "s") == [0, 1, 2]  # ceil(2.5)
    drawn = selection.select(items, "random:4", 7, "s")
    assert drawn == selection.select(items, "random:4", 7, "s") and len(set(drawn)) == 4
    assert drawn != selection.select(items, "random:4", 7, "other source")
    assert selection.select(["a/NextQA/1", "b/ego4d/2", "c/youtube/3"], "all", 0, "s", ["nextqa", "EGO4D"]) == \
        ["a/NextQA/1", "b/ego4d/2"]
    for bad in ("last:3", "first:0", "first:x", "random:200%"):
        with pytest.raises(UserError, match="selection"):
            selection.select(items, bad, 0, "s")
    docs = selection.list_documents(os.path.join(files[0], "MMC4-core"))
    assert [os.path.basename(d) for d in selection.select(docs, "end:1", 0, "s")] == ["docs_shard_10_v3.jsonl"]


def test_bad_data_is_counted_per_source_named_once_and_an_empty_source_is_an_error(files, caplog):
    root, nav, overrides = files
    with caplog.at_level(logging.WARNING):
        pipe = pipeline.make_train_pipeline(small_frame_config(*overrides), tiny_tokenizer(), [], 4, 0, 0, 1)
    assert pipe.read_skipped["video_qa"] == {"missing video": 1, "placeholder count": 1}
    assert pipe.read_skipped["mmc4"] == {"no images": 1} and pipe.read_skipped["scanqa"] == {"missing frames": 1}
    assert sum("missing video" in r.message for r in caplog.records) == 1
    it = iter(pipe.dataset)
    seen = collections.Counter()
    with caplog.at_level(logging.WARNING):
        for _ in range(3 * pipe.batches_per_epoch):
            seen.update(pipe.source_names[k] for k in next(it)["source"])
    assert set(seen) == {"nav", "video_qa", "scanqa", "mmc4"}
    counts = pipe.windows_skipped.counts  # the corrupt video and the broken image, each replaced when drawn
    assert counts["unreadable video"] > 0 and counts["unreadable image"] > 0
    assert pipe.windows_skipped.by_source == {"video_qa": counts["unreadable video"], "mmc4": counts["unreadable image"]}
    assert sum("corrupt.mp4" in r.message for r in caplog.records) == 1  # named once however often it is drawn
    empty = os.path.join(root, "empty.json")
    with open(empty, "w") as f:
        json.dump([{"id": 1, "video": "x.mp4", "data_source": "d", "conversations": []}], f)
    only_bad = [f"mixture.sources=[{{name: qa, kind: llava_video, media: {root}, annotations: [{{path: {empty}}}]}}]"]
    with pytest.raises(UserError, match="'qa'.*no usable items.*malformed record"):
        pipeline.make_train_pipeline(small_frame_config(*only_bad), tiny_tokenizer(), [], 1, 0, 0, 1)


def _sources_of(pipe, batches):
    return collections.Counter(pipe.source_names[k] for b in batches for k in b["source"])


def test_the_proportional_mixture_follows_the_sizes(files):
    _, _, overrides = files
    pipe = pipeline.make_train_pipeline(small_frame_config(*overrides), tiny_tokenizer(), [], 4, 0, 0, 1)
    it = iter(pipe.dataset)
    drawn = _sources_of(pipe, [next(it) for _ in range(2 * pipe.batches_per_epoch)])
    total = sum(drawn.values())
    for name, size in zip(pipe.source_names, pipe.source_sizes):  # skipped samples are dropped: within 4 rows
        assert abs(drawn[name] - total * size / sum(pipe.source_sizes)) <= 4 + pipe.windows_skipped.by_source[name]


def test_task_grouped_steps_are_single_source_and_resume_exactly(files):
    _, _, overrides = files
    config = small_frame_config(*overrides, "mixture.order=task_grouped")
    pipe = pipeline.make_train_pipeline(config, tiny_tokenizer(), [], 2, 0, 0, 1)
    it = iter(pipe.dataset)
    batches = [next(it) for _ in range(pipe.batches_per_epoch)]
    assert all(len(set(b["source"].tolist())) == 1 for b in batches)  # bad items replaced within their source
    full = {n: s // 2 for n, s in zip(pipe.source_names, pipe.source_sizes)}  # megabatches of 2, last one dropped
    assert {n: c // 2 for n, c in _sources_of(pipe, batches).items()} == full
    assert pipe.windows_skipped.by_source["video_qa"] > 0  # the corrupt video, replaced
    state = it.get_state()
    after = [next(it) for _ in range(3)]
    again = iter(pipeline.make_train_pipeline(config, tiny_tokenizer(), [], 2, 0, 0, 1).dataset)
    again.set_state(state)
    for a, b in zip(after, [next(again) for _ in range(3)]):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_the_stage_two_mixture_in_the_docs_is_a_valid_config():
    import re

    import yaml

    from streamvln_jax.config import Config, from_dict

    text = open(os.path.join(os.path.dirname(__file__), "..", "docs", "training.md")).read()
    block = re.search(r"```yaml\n(mixture:.*?)```", text, re.S).group(1)
    mix = from_dict(Config, yaml.safe_load(block)).mixture
    assert mix.order == "task_grouped" and [s.kind for s in mix.sources] == ["trajectories", "llava_video", "scanqa", "mmc4"]
    assert mix.sources[1].annotations[2].selection == "random:140000" and mix.sources[3].annotations[0].selection == "end:1400"
