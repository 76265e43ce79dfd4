"""GridWorld-QA: video QA about GridWorld-CE trajectories, written in the LLaVA-Video-178K layout (mp4 + a JSON
list, docs/data_format.md, "Co-training sources"), so it trains through the same `llava_video` reader.

    streamvln-jax make-qa --trajectories runs/quickstart/trajectories --scenes runs/quickstart/data/scenes \\
        --out runs/quickstart/gridworld_qa

Every clip is the first `--clip-steps` frames of a collected trajectory (rgb, depth and poses as `collect`
writes them). Its questions are answered from the scene and the clip alone, never from the instruction:

* which objects (colour and category) came into view: an object is seen in a frame when its centre lies inside
  the horizontal field of view, within VIEW_RANGE of the camera, with no wall column on the straight line to it;
* whether a wall (or furniture) is close ahead in the last frame: the median depth of the centre of the image;
* which side is more open in the last frame: the mean depth of the left third against the right third;
* how many times the camera turned: the turn actions in the clip.

    <out>/gridworld_qa.json          [{"id", "data_source": "clips", "video": "<name>.mp4", "conversations"}]
    <out>/clips/<name>.mp4           H.264, one frame per step at FPS
"""

from __future__ import annotations

import argparse
import os

import numpy as np

VIEW_RANGE = 5.0  # m
CLOSE_AHEAD = 1.0  # m, median depth of the image centre
FPS = 4
DATA_SOURCE = "clips"
ANNOTATIONS = "gridworld_qa.json"
QUESTIONS = {
    "objects": "Which pieces of furniture did the camera see? Name their colours.",
    "wall": "At the end of the video, is there an obstacle less than one metre ahead?",
    "open": "At the end of the video, which side is more open, left or right?",
    "turns": "How many times did the camera turn?",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trajectories", required=True, help="a trajectory folder written by collect (with depth)")
    parser.add_argument("--scenes", required=True,
                        help="the scenes folder of its episodes: <make-episodes --out>/scenes")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--clip-steps", type=int, default=32, help="frames per clip (default 32)")
    parser.add_argument("--hfov", type=float, default=79.0, help="horizontal field of view in degrees (sim.hfov)")


def run(args) -> int:
    written = write_gridworld_qa(args.trajectories, args.scenes, args.out, args.clip_steps, args.hfov)
    print(f"wrote {written} video QA records to {os.path.join(args.out, ANNOTATIONS)}")
    return 0


def scene_path(scenes_dir: str, video: str) -> str:
    """The scene file of a trajectory video images/<scene>_<dataset>_<id> (make-episodes' layout)."""
    from streamvln_jax.sim.episodes_gen import scene_id

    return os.path.join(scenes_dir, scene_id(os.path.basename(video).rsplit("_", 2)[0]))


def seen_objects(scene, poses: np.ndarray, hfov_deg: float) -> list[int]:
    """Object indices in the order they first come into view over the camera poses [L,4,4]."""
    from streamvln_jax.sim.scene import world_to_cell

    boxes = np.asarray(scene.object_boxes)
    live = np.flatnonzero(np.asarray(scene.object_category) >= 0)
    centres = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], axis=1)
    walls = np.asarray(scene.height) >= float(scene.ceiling) - 1e-3
    object_ids = np.asarray(scene.object_ids)
    order: list[int] = []
    for pose in poses:
        eye, forward = pose[[0, 2], 3], pose[[0, 2], 2]
        for k in live:
            if k in order:
                continue
            offset = centres[k] - eye
            distance = float(np.linalg.norm(offset))
            angle = np.degrees(np.arccos(np.clip(offset @ forward / max(distance * np.linalg.norm(forward), 1e-6),
                                                 -1, 1)))
            if distance > VIEW_RANGE or angle > hfov_deg / 2:
                continue
            points = eye + np.linspace(0, 1, max(2, int(distance / 0.025)))[:, None] * offset
            cells = world_to_cell(scene, points)
            clear = not any(walls[i, j] and object_ids[i, j] != k for i, j in cells)
            if clear:
                order.append(int(k))
    return order


def clip_answers(scene, poses: np.ndarray, depth_last: np.ndarray, actions, hfov_deg: float) -> dict:
    from streamvln_jax.sim.scene import COLOURS, OBJECT_CATEGORIES

    seen = seen_objects(scene, poses, hfov_deg)
    names = [f"a {COLOURS[int(scene.object_colour[k])]} {OBJECT_CATEGORIES[int(scene.object_category[k])][0]}"
             for k in seen]
    h, w = depth_last.shape
    centre = depth_last[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
    left, right = depth_last[:, : w // 3].mean(), depth_last[:, 2 * w // 3:].mean()
    turns = sum(a in (2, 3) for a in actions)
    return {
        "objects": "A" + (", ".join(names) + ".")[1:] if names else "No furniture.",
        "wall": "Yes." if float(np.median(centre)) < CLOSE_AHEAD else "No.",
        "open": "Left." if left > right else "Right.",
        "turns": f"{turns} time{'s' if turns != 1 else ''}.",
    }


def qa_record(name: str, answers: dict) -> dict:
    turns = []
    for k, (key, question) in enumerate(QUESTIONS.items()):
        turns += [{"from": "human", "value": ("<image>\n" if k == 0 else "") + question},
                  {"from": "gpt", "value": answers[key]}]
    return {"id": name, "data_source": DATA_SOURCE, "video": f"{name}.mp4", "conversations": turns}


def write_gridworld_qa(trajectories: str, scenes_dir: str, out: str, clip_steps: int = 32,
                       hfov_deg: float = 79.0) -> int:
    """Write the QA set of every trajectory with depth; returns the number of records."""
    from streamvln_jax.data import trajectories as traj_lib
    from streamvln_jax.data.video import write_mp4
    from streamvln_jax.errors import UserError
    from streamvln_jax.sim.scene import load_scene
    from streamvln_jax.vlnce.files import write_json_atomic

    data = traj_lib.load_trajectories([trajectories], verify_frames=False)
    os.makedirs(os.path.join(out, DATA_SOURCE), exist_ok=True)
    scenes, records = {}, []
    for episode in data.episodes:
        if episode.depth_paths is None or episode.poses_path is None:
            raise UserError(f"{episode.name}: no depth/ or poses.npy (GridWorld-QA needs collect's full output)")
        path = scene_path(scenes_dir, episode.video)
        if path not in scenes:
            if not os.path.exists(path):
                raise UserError(f"{episode.name}: scene {path} not found (--scenes is make-episodes' scenes/)")
            scenes[path] = load_scene(path)
        n = min(clip_steps, len(episode.actions))
        name = os.path.basename(episode.video)
        frames = [np.asarray(traj_lib.load_frame(p)) for p in episode.frame_paths[:n]]
        write_mp4(os.path.join(out, DATA_SOURCE, f"{name}.mp4"), frames, fps=FPS)
        depth = traj_lib.load_depth(episode)[n - 1]
        # actions[t] is taken after frame t (windows.shifted_actions): the clip's turns are actions 1..n-1
        answers = clip_answers(scenes[path], traj_lib.load_poses(episode)[:n], depth, episode.actions[1:n], hfov_deg)
        records.append(qa_record(name, answers))
    write_json_atomic(os.path.join(out, ANNOTATIONS), records, indent=0)
    return len(records)
