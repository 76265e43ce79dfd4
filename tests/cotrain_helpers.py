"""A small co-training mixture in the releases' formats (no tests here): mp4 videos encoded by PyAV with the
LLaVA-Video-178K QA JSON, ScanNet-style jpg folders written by PIL with ScanQA / SQA3D JSON, MMC4 documents as
.jsonl and .json with their images, plus one bad item of each kind the readers must skip."""

from __future__ import annotations

import json
import os

import numpy as np
from PIL import Image

from streamvln_jax.data import video

VIDEO_FRAMES = 40  # frames per mp4; frame k is a flat grey of level 5 * k (decoded frames identify themselves)
QA_FRAMES = 4  # frames per video / scene sample in the tiny mixture


def grey(level: int, height: int = 48, width: int = 64) -> np.ndarray:
    return np.full((height, width, 3), level, np.uint8)


def write_videos(root: str, names, frames: int = VIDEO_FRAMES, fps: int = 10) -> None:
    for name in names:
        path = os.path.join(root, name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        video.write_mp4(path, [grey(5 * k) for k in range(frames)], fps=fps)


def qa_record(i: int, video_path: str, source: str, question: str = "What colour is the wall?") -> dict:
    return {"id": f"v{i}", "data_source": source, "video": video_path,
            "conversations": [{"from": "human", "value": f"<image>\n{question}"}, {"from": "gpt", "value": "Grey."},
                              {"from": "human", "value": "Is it bright?"}, {"from": "gpt", "value": "No."}]}


def write_video_qa(root: str, good: int = 6) -> tuple[str, str]:
    """(annotation json, media root); `good` usable records, then a missing, a corrupt and a two-<image> one."""
    media = os.path.join(root, "LLaVA-Video-178K")
    names = [f"academic_source/NextQA/{i:04d}.mp4" for i in range(good)]
    write_videos(os.path.join(media, "0_30_s_academic_v0_1"), names)
    corrupt = os.path.join(media, "0_30_s_academic_v0_1", "academic_source/NextQA/corrupt.mp4")
    with open(corrupt, "wb") as f:
        f.write(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 4)
    records = [qa_record(i, n, "0_30_s_academic_v0_1") for i, n in enumerate(names)]
    records.append(qa_record(90, "academic_source/NextQA/missing.mp4", "0_30_s_academic_v0_1"))
    records.append(qa_record(91, "academic_source/NextQA/corrupt.mp4", "0_30_s_academic_v0_1"))
    records.append(qa_record(92, names[0], "0_30_s_academic_v0_1", "<image> and again <image>?"))
    path = os.path.join(root, "0_30_s_academic_oe_v0_1_qa_processed.json")
    with open(path, "w") as f:
        json.dump(records, f)
    return path, media


def write_scanqa(root: str, scenes: int = 3, jpgs: int = 95) -> tuple[str, str]:
    """(annotation json, media root): scenes of `jpgs` frames (frame k's grey level is k), two questions each
    (one with <video>, one with a lone <image>) and one record of a scene that has no folder."""
    media = os.path.join(root, "ScanNet")
    records = []
    for s in range(scenes):
        folder = os.path.join(media, "scannet", f"scene{s:04d}_00")
        os.makedirs(folder, exist_ok=True)
        for k in range(jpgs):
            Image.fromarray(grey(k, 48, 64)).save(os.path.join(folder, f"{k}.jpg"), quality=95)
        for q, marker in enumerate(("<video>", "<image>")):
            records.append({"id": 2 * s + q, "video": f"scannet/scene{s:04d}_00",
                            "conversations": [{"from": "human", "value": f"{marker}\nWhat is left of the sofa?"},
                                              {"from": "gpt", "value": "a lamp"}],
                            "metadata": {"dataset": "scanqa" if q == 0 else "sqa3d", "question_type": "what"}})
    records.append({"id": 99, "video": "scannet/scene9999_00", "conversations": records[0]["conversations"],
                    "metadata": {"dataset": "scanqa"}})
    path = os.path.join(media, "scanqa_annotations.json")
    with open(path, "w") as f:
        json.dump(records, f)
    return path, media


def mmc4_document(k: int, images: list[tuple[str, int]], sentences=None) -> dict:
    sentences = sentences or [f"Sentence {j} of doc {k}. " for j in range(4)]
    return {"url": f"https://example.com/{k}", "text_list": sentences,
            "image_info": [{"image_name": n, "raw_url": f"https://example.com/{n}", "matched_text_index": i,
                            "matched_sim": 0.3, "face_detections": None} for n, i in images],
            "similarity_matrix": [[0.1] * len(sentences) for _ in images]}


def write_mmc4(root: str, docs: int = 6) -> tuple[str, str]:
    """(folder of docs_shard_{N}_v3.jsonl files plus one local .json, image folder); one document has no
    images and one names an image that is not a readable image."""
    folder, media = os.path.join(root, "MMC4-core"), os.path.join(root, "MMC4-core", "images")
    os.makedirs(media, exist_ok=True)
    for k in range(docs):
        Image.fromarray(grey(20 * k + 10, 60, 80)).save(os.path.join(media, f"img{k}.jpg"))
    with open(os.path.join(media, "broken.jpg"), "wb") as f:
        f.write(b"not a jpeg")
    shards = {2: [mmc4_document(k, [(f"img{k}.jpg", 2), (f"img{(k + 1) % docs}.jpg", 0)]) for k in range(docs // 2)],
              10: [mmc4_document(k, [(f"img{k}.jpg", 1)]) for k in range(docs // 2, docs)]}
    shards[10].append(mmc4_document(50, []))  # zero images
    for n, documents in shards.items():
        with open(os.path.join(folder, f"docs_shard_{n}_v3.jsonl"), "w") as f:
            f.write("".join(json.dumps(d) + "\n" for d in documents))
    with open(os.path.join(folder, "docs_local_11.json"), "w") as f:
        json.dump([mmc4_document(60, [("broken.jpg", 0)])], f)
    return folder, media


def mixture_overrides(root: str, nav_folder: str, order: str = "proportional", weight: float = 0.0) -> list[str]:
    """key=value overrides of a mixture of every source kind, written under `root` (weight 0: by size)."""
    qa, qa_media = write_video_qa(root)
    scan, scan_media = write_scanqa(root)
    docs, docs_media = write_mmc4(root)
    sources = [
        {"name": "nav", "kind": "trajectories", "annotations": [{"path": nav_folder}]},
        {"name": "video_qa", "kind": "llava_video", "media": qa_media, "num_frames": QA_FRAMES,
         "annotations": [{"path": qa, "subset": ["nextqa"]}]},
        {"name": "scanqa", "kind": "scanqa", "media": scan_media, "num_frames": QA_FRAMES,
         "annotations": [{"path": scan}]},
        {"name": "mmc4", "kind": "mmc4", "media": docs_media, "annotations": [{"path": docs, "selection": "end:3"}]},
    ]
    for source in sources:
        source["weight"] = weight
    return [f"mixture.sources={json.dumps(sources)}", f"mixture.order={order}"]
