"""Input-pipeline throughput per source at 7B shapes: samples/s on one CPU core, ours against the official order of
work, measured alternately in the same run.

    python tools/bench_data.py [--rounds 5] [--out bench_data.json]
    python tools/bench_data.py --profile nav_ffmpeg      # where one source's CPU time goes (cProfile)

Media are written first (a temporary folder): a navigation episode of 640x480 JPEGs (a 16-frame window: 8 memory
+ 8 turn frames), a 20 s 640x480 30 fps H.264 mp4 (32 frames sampled), a ScanNet-style scene of 320 640x480
JPEGs (every 10th, 32 kept) and an MMC4 document with 6 1024x768 JPEGs. The frames are smooth random fields with
fine noise, so that JPEG and H.264 work as on camera images.

    ours       the pipeline's own builders (data/pipeline.WindowBuilder, data/sources.ConversationSource): uint8
               frames (normalised on the device); navigation frames by data.frame_decoder, `nav` through PIL
               decode + bicubic resize (the inference preprocessing, data/image.py), `nav_ffmpeg` scaled from
               the JPEG's YUV by FFmpeg, the messages every window shares tokenised once; video frames converted
               only when sampled and scaled straight from YUV by FFmpeg; document JPEGs decoded at a reduced DCT
               scale when still >= 384 px
    official   every frame decoded to full-size RGB (every video frame decoded, the sampled ones converted), then
               transformers' SigLIP image processor (PIL bicubic resize, rescale, normalise, float32), as the
               official loaders call it; every message of a sample tokenised

Two lines follow: the navigation window's frames through PIL decode + resize alone against the official approach
(the bound of data.frame_decoder=pil), and augmented navigation windows (data.augment=true) by decoder. A last
table compares pixels: 16 GridWorld-CE renders and 16 camera-like frames at 640x480, written as JPEGs as
collection writes them, through each decoder's path against preprocess_rgb of the raw frame (what the agent
sees at inference) and against each other.

The process is pinned to one core (os.sched_setaffinity) and timed in CPU seconds (time.process_time: every
thread of this process, so a decoder's threads count), so the figures are per core and a loaded machine's other
processes do not enter them. Prints the tables and writes JSON; docs/training.md, "Input throughput per source"
turns them into host cores per 7B step.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from streamvln_jax.config import FRAME_DECODERS, AnnotationConfig, SourceConfig, load_config  # noqa: E402
from streamvln_jax.data import image as image_ops  # noqa: E402
from streamvln_jax.data import pipeline, sources, trajectories, video, windows  # noqa: E402
from streamvln_jax.testing import camera_like  # noqa: E402
from streamvln_jax.text import dialogue  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
NAV = {"pil": "nav", "ffmpeg": "nav_ffmpeg"}  # data.frame_decoder -> the table's row
# ../shared/real next to the repository (a worktree one level deeper sees it at ../../shared)
QWEN2 = next((p for p in (os.path.join(ROOT, *up, "shared", "real", "qwen2_tokenizer") for up in ([".."], ["..", ".."]))
              if os.path.isdir(p)), None)


def write_media(root: str, rng) -> dict:
    nav = os.path.join(root, "nav")
    actions = [-1] + [1, 1, 2, 1] * 16  # 65 frames: the window at start 32 has 8 memory + 8 turn frames
    frames = [camera_like(rng, 480, 640) for _ in range(len(actions))]
    records = [trajectories.write_episode(nav, 0, "images/bench_R2R_000000", frames, actions, ["Walk to the door."])]
    trajectories.write_annotations(nav, records)

    media = os.path.join(root, "video")
    os.makedirs(os.path.join(media, "src"), exist_ok=True)
    base = camera_like(rng, 480 + 300, 640 + 300)
    video.write_mp4(os.path.join(media, "src", "clip.mp4"),
                    [base[k // 2: k // 2 + 480, k // 3: k // 3 + 640] for k in range(600)], fps=30)
    qa = os.path.join(root, "qa.json")
    turns = [{"from": "human", "value": "<image>\nWhat happens in the video?"},
             {"from": "gpt", "value": "A person walks through a kitchen and opens the fridge."}]
    with open(qa, "w") as f:
        json.dump([{"id": 0, "data_source": "src", "video": "clip.mp4", "conversations": turns}], f)

    scene = os.path.join(root, "scannet", "scannet", "scene0000_00")
    os.makedirs(scene)
    for k in range(320):
        Image.fromarray(camera_like(rng, 480, 640)).save(os.path.join(scene, f"{k}.jpg"), quality=90)
    scan = os.path.join(root, "scanqa.json")
    with open(scan, "w") as f:
        json.dump([{"id": 0, "video": "scannet/scene0000_00", "metadata": {},
                    "conversations": [{"from": "human", "value": "<video>\nWhat is left of the sofa?"},
                                      {"from": "gpt", "value": "a lamp"}]}], f)

    images = os.path.join(root, "mmc4")
    os.makedirs(images)
    for k in range(6):
        Image.fromarray(camera_like(rng, 768, 1024)).save(os.path.join(images, f"{k}.jpg"), quality=90)
    doc = os.path.join(root, "docs_shard_0_v3.jsonl")
    with open(doc, "w") as f:
        f.write(json.dumps({"url": "u", "text_list": [f"Sentence {j}. " * 8 for j in range(12)],
                            "image_info": [{"image_name": f"{k}.jpg", "matched_text_index": 2 * k} for k in range(6)],
                            "similarity_matrix": []}) + "\n")
    return {"nav": nav, "qa": (qa, media), "scanqa": (scan, os.path.join(root, "scannet")), "mmc4": (doc, images)}


def official_frames(processor, images) -> np.ndarray:
    return processor(images=images, return_tensors="np")["pixel_values"]


def official_video(processor, path: str, count: int) -> np.ndarray:
    """Every frame decoded (decord's get_batch decodes up to the last sampled frame too), the sampled ones
    converted to full-size RGB, then the processor."""
    import av

    with av.open(path) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        wanted = set(video.uniform_indices(stream.frames, count).tolist())
        frames = [f.to_ndarray(format="rgb24") for k, f in enumerate(container.decode(stream)) if k in wanted]
    return official_frames(processor, [Image.fromarray(f) for f in frames])


def seven_b(*overrides: str):
    return load_config(os.path.join(ROOT, "configs", "streamvln_7b.yaml"), ["data.augment=false",
                                                                            "data.length_buckets=[8192]", *overrides])


def builders(media: dict, tokenizer):
    """The samples of every source as ours builds them, and the augmented navigation windows (data.augment=true)
    by decoder."""
    out, augmented = {}, {}
    for decoder in FRAME_DECODERS:
        for augment, into in (("false", out), ("true", augmented)):
            nav = pipeline.navigation_source(seven_b(f"data.frame_decoder={decoder}", f"data.augment={augment}"),
                                             tokenizer, "nav", [media["nav"]])
            spec = next(s for s in nav.specs if s[2] == 32)  # 8 memory + 8 turn frames
            into[NAV[decoder]] = (lambda nav=nav, spec=spec: nav(spec, np.random.default_rng(0)), nav)
    config = seven_b()
    for name, kind in (("video_qa", "llava_video"), ("scanqa", "scanqa"), ("mmc4", "mmc4")):
        path, root = media["qa" if name == "video_qa" else name]
        src = pipeline.conversation_source(config, tokenizer, SourceConfig(
            name=name, kind=kind, media=root, annotations=(AnnotationConfig(path=path),)), seed=0)
        out[name] = (lambda src=src: src(src.specs[0], np.random.default_rng(0)), src)
    return out, augmented


def official(name: str, source, processor, tokenizer):
    """The official order of work for the same sample: full-size decode + processor, then the same tokens."""
    if name in NAV.values():
        build = source.build
        spec = next(s for s in source.specs if s[2] == 32)
        episode = build.episodes[spec[0]]

        def run():  # every message tokenised, as upstream does per sample
            plan = windows.plan_window(episode.actions, int(spec[2]), build.geometry)
            dialogue.encode_window_dialogue(tokenizer, episode.instructions[0], plan.turn_actions,
                                            bool(plan.memory_frames), [0] * len(plan.turn_frames))
            return official_frames(processor, [Image.open(episode.frame_paths[t]).convert("RGB") for t in plan.frames])
        return run
    item = source.items[0]

    def run():
        if name == "video_qa":
            pixels = official_video(processor, item.path, item.num_frames)
            turns = item.turns
        else:
            paths = item.frame_paths if name == "scanqa" else item.image_paths
            pixels = official_frames(processor, [Image.open(p).convert("RGB") for p in paths])
            turns = item.turns
        sources.encode_conversation(tokenizer, turns, True)
        return pixels
    return run


def pixels_only(source):
    """The nav window's frames through PIL decode + bicubic resize and nothing else: the pixels training must
    share with inference (data/image.py), so no loader that keeps them can beat this rate."""
    build = source.build
    spec = next(s for s in source.specs if s[2] == 32)
    episode = build.episodes[spec[0]]
    plan = windows.plan_window(episode.actions, int(spec[2]), build.geometry)
    paths = [episode.frame_paths[t] for t in plan.frames]
    return lambda: [build.frame(p, None) for p in paths]


def gridworld_views(count: int, seed: int = 0) -> list[np.ndarray]:
    """640x480 first-person GridWorld-CE renders from random free poses of two generated scenes."""
    from streamvln_jax.sim import core
    from streamvln_jax.sim.scene import cell_to_world, generate_scene

    params = core.EnvParams.from_config(None, height=480, width=640, render=True)
    rng = np.random.default_rng(seed)
    views = []
    for scene_seed in range(2):
        scene = generate_scene(scene_seed, size_range=(6.0, 8.0), pad_to=192)
        device = core.to_device(scene)
        free = np.argwhere(np.asarray(scene.navigable))
        for cell in free[rng.choice(len(free), count // 2, replace=False)]:
            x, z = cell_to_world(scene, cell)
            rgb, _ = core.render(params, device, [x, float(scene.floor_y), z], rng.uniform(-np.pi, np.pi))
            views.append(np.asarray(rgb))
    return views


def pixel_differences(root: str, name: str, raw: list, frame_pil, frame_ffmpeg, size: int) -> dict:
    """Mean and max |difference| (levels, at `size`) of the training frames of `raw`, written as collection writes
    them (trajectories.write_episode), against what inference sees (preprocess_rgb of the raw frame)."""
    record = trajectories.write_episode(root, 0, f"images/{name}_R2R_000000", raw, [-1] + [1] * (len(raw) - 1),
                                        ["x"])
    paths = trajectories.list_frames(os.path.join(root, record["video"], "rgb"), ".jpg")
    pairs = {"pil_vs_raw": [], "ffmpeg_vs_raw": [], "ffmpeg_vs_pil": []}
    for frame, path in zip(raw, paths):
        inference = image_ops.preprocess_rgb(frame, size).astype(np.int16)
        pil, ffmpeg = frame_pil(path, None).astype(np.int16), frame_ffmpeg(path, None).astype(np.int16)
        for key, (a, b) in zip(pairs, ((pil, inference), (ffmpeg, inference), (ffmpeg, pil))):
            pairs[key].append(np.abs(a - b))
    return {key: {"mean": float(np.mean(d)), "max": int(np.max(d))} for key, d in pairs.items()}


def pixel_table(root: str, nav_sources: dict, rng) -> dict:
    frame_pil, frame_ffmpeg = (nav_sources[NAV[d]][1].build.frame for d in FRAME_DECODERS)
    size = nav_sources["nav"][1].build.geometry.image_size
    return {name: {"frames": len(raw), "size": size, **pixel_differences(os.path.join(root, name), name, raw,
                                                                         frame_pil, frame_ffmpeg, size)}
            for name, raw in (("gridworld", gridworld_views(16)),
                              ("camera_like", [camera_like(rng, 480, 640) for _ in range(16)]))}


def print_pixel_table(result: dict) -> None:
    print(f"\n| levels at {result['gridworld']['size']} px, mean / max | frames | (a) PIL path vs inference "
          "| (b) FFmpeg path vs inference | (c) FFmpeg vs PIL path |")
    print("|---|---|---|---|---|")
    for name, r in result.items():
        cells = " | ".join(f"{r[k]['mean']:.2f} / {r[k]['max']}" for k in ("pil_vs_raw", "ffmpeg_vs_raw", "ffmpeg_vs_pil"))
        print(f"| {name} 640x480, JPEG q{trajectories.JPEG_QUALITY} | {r['frames']} | {cells} |")


def profile(fn, samples: int = 20) -> int:
    import cProfile
    import pstats

    fn()
    profiler = cProfile.Profile(time.process_time)
    profiler.runcall(lambda: [fn() for _ in range(samples)])
    pstats.Stats(profiler).sort_stats("tottime").print_stats(12)
    return 0


def timed(fn, n: int) -> float:
    start = time.process_time()
    for _ in range(n):
        fn()
    return n / (time.process_time() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--samples", type=int, default=3, help="samples per source and round")
    parser.add_argument("--out", default="bench_data.json")
    parser.add_argument("--profile", choices=[*NAV.values(), "video_qa", "scanqa", "mmc4"],
                        help="instead: cProfile 20 samples of this source (ours) and print where the CPU time goes")
    args = parser.parse_args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from transformers import SiglipImageProcessorPil

    from streamvln_jax.text.tokenizer import build_qwen2_tokenizer, build_tiny_tokenizer

    processor = SiglipImageProcessorPil(size={"height": 384, "width": 384})
    if QWEN2:
        tokenizer = build_qwen2_tokenizer(os.path.join(QWEN2, "vocab.json"), os.path.join(QWEN2, "merges.txt"))
    else:
        print("../shared/real/qwen2_tokenizer not found: a tiny tokenizer (shorter token counts)")
        tokenizer = build_tiny_tokenizer(["Walk to the door. What happens in the video?"], vocab_size=600)
    with tempfile.TemporaryDirectory() as root:
        rng = np.random.default_rng(0)
        media = write_media(root, rng)
        ours, augmented = builders(media, tokenizer)
        if args.profile:
            return profile(ours[args.profile][0])
        theirs = {name: official(name, src, processor, tokenizer) for name, (_, src) in ours.items()}
        rates = {name: {"ours": [], "official": []} for name in ours}
        bound, bound_rates = pixels_only(ours["nav"][1]), []
        augmented_rates = {name: [] for name in augmented}
        for name, (fn, _) in [*ours.items(), *augmented.items()]:  # warm-up (imports, first decode)
            sample = fn()
            assert sources.SKIPPED not in sample, sample
            if name in theirs:
                theirs[name]()
                rates[name]["frames"] = int(len(sample["frames"]))
                rates[name]["tokens"] = int(len(sample["input_ids"]))
        for _ in range(args.rounds):
            for name, (fn, _) in ours.items():
                rates[name]["official"].append(timed(theirs[name], args.samples))
                rates[name]["ours"].append(timed(fn, args.samples))
            bound_rates.append(timed(bound, args.samples))
            for name, (fn, _) in augmented.items():
                augmented_rates[name].append(timed(fn, args.samples))
        pixels = pixel_table(os.path.join(root, "pixels"), ours, rng)
    print("| source | frames | tokens | official samples/s/core | ours samples/s/core | ratio |")
    print("|---|---|---|---|---|---|")
    result = {"pixels": pixels}
    for name, r in rates.items():
        o, t = float(np.median(r["official"])), float(np.median(r["ours"]))
        ratio = float(np.median(np.asarray(r["ours"]) / np.asarray(r["official"])))
        result[name] = {"frames": r["frames"], "tokens": r["tokens"], "official": o, "ours": t, "ratio": ratio}
        print(f"| {name} | {r['frames']} | {r['tokens']} | {o:.2f} | {t:.2f} | {ratio:.2f}x |")
    nav_official = np.asarray(rates["nav"]["official"])
    result["nav_pixels_only"] = {"rate": float(np.median(bound_rates)),
                                 "ratio": float(np.median(np.asarray(bound_rates) / nav_official))}
    print(f"nav window, PIL decode + bicubic resize of its frames alone: {result['nav_pixels_only']['rate']:.2f} "
          f"samples/s/core, {result['nav_pixels_only']['ratio']:.2f}x the official approach (the most a loader "
          "that keeps PIL's pixels can reach)")
    pil, ffmpeg = (np.asarray(augmented_rates[NAV[d]]) for d in FRAME_DECODERS)
    result["nav_augmented"] = {"pil": float(np.median(pil)), "ffmpeg": float(np.median(ffmpeg)),
                               "ffmpeg_over_pil": float(np.median(ffmpeg / pil))}
    print(f"nav window with data.augment=true: pil {result['nav_augmented']['pil']:.2f}, ffmpeg "
          f"{result['nav_augmented']['ffmpeg']:.2f} samples/s/core (ffmpeg / pil "
          f"{result['nav_augmented']['ffmpeg_over_pil']:.2f}x)")
    print_pixel_table(pixels)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
