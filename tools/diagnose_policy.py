"""Why the quickstart's trained policy navigates as it does: measurements on a quickstart output folder.

    python tools/diagnose_policy.py --run runs/quickstart [--steps 0,100,final] [--out DIR] [--config YAML]

Prints one JSON report (also written to DIR/diagnosis.json, DIR defaulting to RUN/diagnose) with:

* alignment: for every oracle trajectory with poses, the stored label of step t against the camera motion from
  frame t to frame t+1 (a 4 x 4 table label x observed motion: forward, left, right, none), also with the label
  shifted by one step, which must disagree if the check can see a misalignment;
* stop: how often STOP appears among the supervised action tokens and the windows;
* teacher_forced: per checkpoint (step 0 = the untrained model, orbax steps under RUN/train/checkpoints, "final" =
  RUN/train) and per trajectory set (training trajectories; held-out oracle trajectories on val_unseen, collected
  into DIR/val_trajectories once; RUN/noisy, the noise-injected set, when the run has one): the 4-way greedy
  action choice against the label at every supervised action token (confusion matrix, per-action recall, the
  first action of a turn apart), and the cross-entropy of the action tokens and of the other supervised tokens;
* wall_probe: can the frame show that FORWARD is blocked? Random poses in the train / val scenes, label = a
  forward step would collide; a ridge classifier on 4x4-pooled RGB (the token grid) and on the model's 16 visual
  tokens, fitted on train scenes and scored on val scenes (balanced accuracy; 0.5 = blind);
* rollouts: the evaluated episodes of RUN/eval/<policy>: how episodes end, how many FORWARDs hit a wall, the
  longest run of blocked FORWARDs; a contact sheet of the turn frames and actions of a few failing episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

from streamvln_jax.train.probes import ACTION_NAMES, action_forward, teacher_forced, window_samples

MOTION_NAMES = ("none", "forward", "left", "right")


# ---------------------------------------------------------------------------------------------- alignment


def camera_yaw(pose: np.ndarray) -> np.ndarray:
    """Yaw of camera-to-world poses [..., 4, 4] (the camera's z axis is (-sin yaw, 0, -cos yaw))."""
    z = pose[..., :3, 2]
    return np.arctan2(-z[..., 0], -z[..., 2])


def observed_motion(poses: np.ndarray, turn_degrees: float = 15.0) -> np.ndarray:
    """Motion class (index into MOTION_NAMES) of each step t -> t+1 of poses [L, 4, 4]: [L-1]."""
    step = np.linalg.norm(poses[1:, [0, 2], 3] - poses[:-1, [0, 2], 3], axis=-1)
    dyaw = np.degrees(np.angle(np.exp(1j * (camera_yaw(poses[1:]) - camera_yaw(poses[:-1])))))
    half = turn_degrees / 2
    return np.where(dyaw > half, 2, np.where(dyaw < -half, 3, np.where(step > 1e-3, 1, 0)))


def label_alignment(episodes) -> dict:
    """Label of step t (shifted actions, the training target after frame t) x motion t -> t+1, and the same
    with the label of step t-1 (a one-step misalignment)."""
    from streamvln_jax.data.trajectories import load_poses
    from streamvln_jax.data.windows import shifted_actions

    aligned = np.zeros((4, 4), np.int64)
    shifted = np.zeros((4, 4), np.int64)
    for episode in episodes:
        if episode.poses_path is None:
            continue
        motion = observed_motion(load_poses(episode))
        labels = np.asarray(shifted_actions(episode.actions))[:-1]  # the last label is the final STOP
        np.add.at(aligned, (labels, motion), 1)
        np.add.at(shifted, (labels[:-1], motion[1:]), 1)
    expected = {0: None, 1: 1, 2: 2, 3: 3}  # STOP never precedes a motion inside a trajectory

    def agree(m):
        return float(sum(m[a, b] for a, b in expected.items() if b is not None) / max(m.sum(), 1))

    return {"label_x_motion": aligned.tolist(), "agreement": agree(aligned),
            "label_prev_step_x_motion": shifted.tolist(), "agreement_if_shifted_by_one": agree(shifted),
            "rows": ACTION_NAMES, "columns": MOTION_NAMES}


# ---------------------------------------------------------------------------------------------- STOP frequency


def stop_frequency(episodes, geometry) -> dict:
    from streamvln_jax.data.windows import plan_window, window_specs

    specs = window_specs([e.actions for e in episodes], [len(e.instructions) for e in episodes],
                         geometry.num_frames)
    counts = np.zeros(4, np.int64)
    windows_with_stop = first_is_stop = turns = 0
    for spec in specs:
        plan = plan_window(episodes[spec.episode].actions, spec.start, geometry)
        flat = [a for turn in plan.turn_actions for a in turn]
        np.add.at(counts, flat, 1)
        windows_with_stop += 0 in flat
        turns += len(plan.turn_actions)
        first_is_stop += sum(t[0] == 0 for t in plan.turn_actions)
    lengths = [len(e.actions) for e in episodes]
    return {"action_tokens": dict(zip(ACTION_NAMES, counts.tolist())), "stop_share": float(counts[0] / counts.sum()),
            "windows": len(specs), "windows_with_stop": windows_with_stop, "turns": turns,
            "turns_starting_with_stop": first_is_stop, "episodes": len(episodes),
            "episode_steps_mean": float(np.mean(lengths)), "episode_steps_max": int(np.max(lengths))}


# ---------------------------------------------------------------------------------------------- checkpoints


def load_checkpoint_params(run: str, step: str):
    """(model config, params) of step "0" (RUN/untrained), "final" (RUN/train) or an orbax train checkpoint."""
    from streamvln_jax.model import load_model_config, load_pretrained

    if step == "0":
        return load_pretrained(os.path.join(run, "untrained"), "float32")
    if step == "final":
        return load_pretrained(os.path.join(run, "train"), "float32")
    import orbax.checkpoint as ocp

    directory = os.path.join(run, "train", "checkpoints")
    manager = ocp.CheckpointManager(directory, item_names=("state",))
    restored = manager.restore(int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    manager.close()
    return load_model_config(os.path.join(run, "untrained")), restored["state"]["params"]


def available_steps(run: str) -> list[str]:
    directory = os.path.join(run, "train", "checkpoints")
    found = sorted(int(n) for n in os.listdir(directory) if n.isdigit()) if os.path.isdir(directory) else []
    return ["0", *map(str, found), "final"]


# ---------------------------------------------------------------------------------------------- wall probe


def _random_poses(scene, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    nav = np.argwhere(np.asarray(scene.navigable))
    cells = nav[rng.integers(0, len(nav), count)]
    res, origin = float(scene.res), np.asarray(scene.origin)
    xz = origin + (cells + rng.uniform(0.1, 0.9, cells.shape)) * res
    position = np.stack([xz[:, 0], np.full(count, float(scene.floor_y)), xz[:, 1]], axis=1).astype(np.float32)
    return position, rng.uniform(-math.pi, math.pi, count).astype(np.float32)


def near_wall_poses(scene, count: int, rng):
    """Poses on navigable cells next to an obstacle, facing it (the states a policy reaches by pressing FORWARD
    into a wall)."""
    nav = np.asarray(scene.navigable)
    cells = np.argwhere(nav)
    edge = [c for c in cells if not nav[max(c[0] - 1, 0):c[0] + 2, max(c[1] - 1, 0):c[1] + 2].all()]
    edge = np.asarray(edge) if edge else cells
    picked = edge[rng.integers(0, len(edge), count)]
    res, origin = float(scene.res), np.asarray(scene.origin)
    yaws = []
    for c in picked:
        free = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di or dj)
                and not nav[np.clip(c[0] + di, 0, nav.shape[0] - 1), np.clip(c[1] + dj, 0, nav.shape[1] - 1)]]
        di, dj = free[rng.integers(len(free))] if free else (1, 0)
        # forward is (-sin yaw, -cos yaw) in (x, z)
        yaws.append(math.atan2(-di, -dj) + rng.uniform(-0.3, 0.3))
    xz = origin + (picked + 0.5) * res
    position = np.stack([xz[:, 0], np.full(count, float(scene.floor_y)), xz[:, 1]], axis=1).astype(np.float32)
    return position, np.asarray(yaws, np.float32)


STUCK_FRACTION = 0.2  # "blocked": a FORWARD moves the agent less than 20% of its step, even sliding along the wall


def probe_set(env, store, scene_ids, per_scene: int, rng):
    """Random poses plus as many poses at walls, rendered; (rgb, blocked)."""
    import jax
    import jax.numpy as jnp

    from streamvln_jax.sim import core, geometry

    def one(scene, position, yaw):
        rgb, depth = core.render(env, scene, position, yaw)
        xz = jnp.stack([position[0], position[2]])
        moved = core.try_step(env, scene, xz, xz + env.forward_step * geometry.forward_xz(yaw))
        h, w = depth.shape[:2]
        ahead = jnp.median(depth[h // 2 - 2: h // 2 + 2, w // 2 - 2: w // 2 + 2])
        return rgb, jnp.sqrt(jnp.sum((moved - xz) ** 2)) < STUCK_FRACTION * env.forward_step, ahead

    batched = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    out = []
    for sid in scene_ids:
        scene = store[sid]
        p1, y1 = _random_poses(scene, per_scene, rng)
        p2, y2 = near_wall_poses(scene, per_scene, rng)
        out.append(jax.device_get(batched(core.to_device(scene), jnp.asarray(np.concatenate([p1, p2])),
                                          jnp.asarray(np.concatenate([y1, y2])))))
    return tuple(np.concatenate(x) for x in zip(*out))


def ridge_probe(train_x, train_y, test_x, test_y, alpha: float = 1.0) -> dict:
    """Balanced-class ridge regression to +-1 labels, thresholded at 0; balanced accuracy on the test set."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    a, b = (train_x - mean) / std, (test_x - mean) / std
    a, b = np.concatenate([a, np.ones((len(a), 1))], 1), np.concatenate([b, np.ones((len(b), 1))], 1)
    y = np.where(train_y, 1.0, -1.0)
    w_class = np.where(train_y, 0.5 / max(train_y.mean(), 1e-6), 0.5 / max(1 - train_y.mean(), 1e-6))
    aw = a * w_class[:, None]
    w = np.linalg.solve(a.T @ aw + alpha * len(a) * np.eye(a.shape[1]), aw.T @ y)
    pred = b @ w > 0
    tpr = float(np.mean(pred[test_y])) if test_y.any() else float("nan")
    tnr = float(np.mean(~pred[~test_y])) if (~test_y).any() else float("nan")
    return {"balanced_accuracy": (tpr + tnr) / 2, "blocked_recall": tpr, "free_recall": tnr}


def knn_probe(train_x, train_y, test_x, test_y, k: int = 5) -> dict:
    """k-nearest-neighbour vote (standardised features): a nonlinear reference for the ridge probe."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    a, b = (train_x - mean) / std, (test_x - mean) / std
    d = (b ** 2).sum(1)[:, None] - 2 * b @ a.T + (a ** 2).sum(1)[None, :]
    votes = train_y[np.argsort(d, axis=1)[:, :k]].mean(1)
    prior = train_y.mean()
    pred = votes > prior  # vote against the class prior, so the majority class is not favoured
    tpr, tnr = float(np.mean(pred[test_y])), float(np.mean(~pred[~test_y]))
    return {"balanced_accuracy": (tpr + tnr) / 2, "blocked_recall": tpr, "free_recall": tnr}


def wall_probe(config, run: str, model_cfg, params, train_scenes, val_scenes, scenes_dir, per_scene: int = 64):
    import jax
    import jax.numpy as jnp

    from streamvln_jax.sim.gridworld import SceneStore
    from streamvln_jax.model import encode_frames
    from streamvln_jax.sim import core

    size = model_cfg.vision.image_size
    env = core.EnvParams.from_config(config.sim, height=size, width=size, render=True)
    store = SceneStore(scenes_dir, [*train_scenes, *val_scenes], env.agent_radius)
    rng = np.random.default_rng(0)
    tr_rgb, tr_stuck, tr_ahead = probe_set(env, store, train_scenes, per_scene, rng)
    te_rgb, te_stuck, te_ahead = probe_set(env, store, val_scenes, per_scene, rng)
    grid = math.isqrt(model_cfg.tokens_per_frame)

    def pooled(rgb, g):
        n, h, w, _ = rgb.shape
        return rgb.reshape(n, g, h // g, g, w // g, 3).mean((2, 4)).reshape(n, -1).astype(np.float64)

    encode = jax.jit(lambda p, x: encode_frames(model_cfg, p, x))  # uint8 frames: normalised inside, as in training

    def tokens(rgb):
        return np.concatenate([np.asarray(encode(params, jnp.asarray(rgb[i:i + 64])))
                               for i in range(0, len(rgb), 64)]).reshape(len(rgb), -1).astype(np.float64)

    features = {f"pixels_{g}x{g}": (pooled(tr_rgb, g), pooled(te_rgb, g)) for g in (grid, 16)}
    features["model_visual_tokens"] = (tokens(tr_rgb), tokens(te_rgb))
    # two labels: FORWARD would be stuck (<20% of a step); a wall straight ahead within NEAR m vs beyond FAR m
    tr_keep, te_keep = (tr_ahead < NEAR) | (tr_ahead > FAR), (te_ahead < NEAR) | (te_ahead > FAR)
    report = {"train_frames": len(tr_rgb), "val_frames": len(te_rgb), "token_grid": grid,
              "stuck_share_val": float(te_stuck.mean()), "wall_near_share_val": float((te_ahead[te_keep] < NEAR).mean()),
              "near_m": NEAR, "far_m": FAR}
    for name, (a, b) in features.items():
        report[name] = {
            "stuck": {"ridge": ridge_probe(a, tr_stuck, b, te_stuck, 10.0), "knn": knn_probe(a, tr_stuck, b, te_stuck)},
            "wall_near": {"ridge": ridge_probe(a[tr_keep], tr_ahead[tr_keep] < NEAR, b[te_keep], te_ahead[te_keep] < NEAR, 10.0),
                          "knn": knn_probe(a[tr_keep], tr_ahead[tr_keep] < NEAR, b[te_keep], te_ahead[te_keep] < NEAR)}}
    return report


NEAR, FAR = 0.6, 1.5  # metres to the surface at the image centre


# ---------------------------------------------------------------------------------------------- rollouts


def rollout_report(config, episodes, scenes_dir: str, eval_dir: str, sheet_dir: str, sheets: int = 3) -> dict:
    """Replays every evaluated episode (actions from results.jsonl) to count blocked FORWARDs; contact sheets
    of the turn frames of the first failing episodes."""
    import jax

    from streamvln_jax.sim.gridworld import SceneStore
    from streamvln_jax.sim import core
    from streamvln_jax.vlnce.results import read_results

    records = read_results(eval_dir)
    by_key = {(e.scene_id, e.episode_id): e for e in episodes}
    size = config.model.vision.image_size
    env = core.EnvParams.from_config(config.sim, height=size, width=size, render=True)
    quiet = dataclasses.replace(env, render=False)
    store = SceneStore(scenes_dir, sorted({r["scene_id"] for r in records}), env.agent_radius)
    step = jax.jit(core.step, static_argnums=0)
    counts = np.zeros(4, np.int64)
    blocked_forward = forward = 0
    ends = {"success": 0, "stopped_elsewhere": 0, "step_limit": 0}
    longest_blocked, sheets_written = [], []
    for record in records:
        episode = by_key[(record["scene_id"], record["episode_id"])]
        success = bool(record["metrics"]["success"])
        stopped = bool(record["actions"]) and record["actions"][-1] == 0
        ends["success" if success else ("stopped_elsewhere" if stopped else "step_limit")] += 1
        scene = core.to_device(store[episode.scene_id])
        arrays = core.to_device(store.episode_arrays(episode))
        draw = not success and len(sheets_written) < sheets
        state, obs = core.reset(env if draw else quiet, scene, arrays)
        frames, run, best = [np.asarray(obs["rgb"])] if draw else [], 0, 0
        for action in record["actions"]:
            state, obs, _ = step(env if draw else quiet, scene, arrays, state, action)
            counts[action] += 1
            if action == 1:
                forward += 1
                hit = bool(state.collided)
                blocked_forward += hit
                run = run + 1 if hit else 0
                best = max(best, run)
            if draw:
                frames.append(np.asarray(obs["rgb"]))
        longest_blocked.append(best)
        if draw:
            sheets_written.append(contact_sheet(os.path.join(sheet_dir, f"{episode.scene_name}_{episode.episode_id}.png"),
                                                frames, record["actions"], record["metrics"]))
    failing = [b for r, b in zip(records, longest_blocked) if not r["metrics"]["success"]]
    return {"episodes": len(records), "ends": ends, "actions": dict(zip(ACTION_NAMES, counts.tolist())),
            "forward_blocked_share": blocked_forward / max(forward, 1),
            "failing_with_10_blocked_forwards_in_a_row": int(sum(b >= 10 for b in failing)),
            "longest_blocked_run_mean_failing": float(np.mean(failing)) if failing else 0.0,
            "contact_sheets": sheets_written}


def contact_sheet(path: str, frames, actions, metrics, per_row: int = 10) -> str:
    """The frames the policy saw at each turn (every 4th), with the actions it chose written under each."""
    from PIL import Image, ImageDraw

    symbols = "S^<>"
    turns = list(range(0, len(actions), 4))
    h, w = frames[0].shape[:2]
    rows = -(-len(turns) // per_row)
    sheet = Image.new("RGB", (per_row * w, rows * (h + 14) + 14), "white")
    draw = ImageDraw.Draw(sheet)
    draw.text((2, 1), f"NE {metrics['distance_to_goal']:.2f} m  success {metrics['success']}  {len(actions)} steps",
              fill="black")
    for k, t in enumerate(turns):
        x, y = (k % per_row) * w, 14 + (k // per_row) * (h + 14)
        sheet.paste(Image.fromarray(frames[t]), (x, y))
        draw.text((x + 2, y + h), f"{t}:" + "".join(symbols[a] for a in actions[t:t + 4]), fill="black")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    sheet.save(path)
    return path


# ---------------------------------------------------------------------------------------------- main


def loss_curve(run: str, every: int = 20) -> dict:
    path = os.path.join(run, "train", "metrics.jsonl")
    if not os.path.exists(path):
        return {}
    with open(path, encoding="utf-8") as f:
        rows = [json.loads(line) for line in f if line.strip()]
    picked = [r for r in rows if r.get("step", 0) % every == 0 or r is rows[-1]]
    return {str(r["step"]): {"loss": round(r["loss"], 4), "lr": r.get("lr")} for r in picked if "loss" in r}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a quickstart --out folder")
    parser.add_argument("--out", default=None, help="report folder (default RUN/diagnose)")
    parser.add_argument("--config", default=None, help="the quickstart's config (default its default)")
    parser.add_argument("--steps", default="all", help="checkpoints: all, or e.g. 0,200,final")
    parser.add_argument("--policy", default="trained_model", help="RUN/eval/<policy> for the rollout section")
    parser.add_argument("--probe-step", default="final", help="the checkpoint whose visual tokens the wall probe reads")
    parser.add_argument("--max-windows", type=int, default=None, help="teacher forcing on the first N windows of a set")
    parser.add_argument("--skip", default="", help="comma list of sections to skip: teacher,probe,rollouts")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    args = parser.parse_args(argv)

    from streamvln_jax import quickstart
    from streamvln_jax.config import load_config
    from streamvln_jax.data.pipeline import geometry_from_config
    from streamvln_jax.data.trajectories import load_trajectories
    from streamvln_jax.collection.collect import collect
    from streamvln_jax.text.tokenizer import load_tokenizer

    run = os.path.abspath(args.run)
    out = os.path.abspath(args.out or os.path.join(run, "diagnose"))
    os.makedirs(out, exist_ok=True)
    skip = set(filter(None, args.skip.split(",")))
    config = load_config(args.config or quickstart._default_config_path(), args.overrides)
    tokenizer = load_tokenizer(os.path.join(run, "tokenizer"))
    train_eps, val_eps = quickstart._episodes(os.path.join(run, "data"))
    scenes_dir = os.path.join(run, "data", "scenes")
    val_dir = os.path.join(out, "val_trajectories")
    if not os.path.exists(os.path.join(val_dir, "annotations.json")):
        collect(val_eps, scenes_dir, val_dir, dataclasses.replace(config, sim=dataclasses.replace(config.sim, max_steps=500)),
                progress=False)
    sets = {"train": load_trajectories([os.path.join(run, "trajectories")]).episodes,
            "val_unseen": load_trajectories([val_dir]).episodes}
    if os.path.exists(os.path.join(run, "noisy", "annotations.json")):  # quickstart --noise: recovery turns
        sets["noisy"] = load_trajectories([os.path.join(run, "noisy")]).episodes
    geometry = geometry_from_config(config)
    report = {"alignment": label_alignment(sets["train"]),
              "stop": {name: stop_frequency(eps, geometry) for name, eps in sets.items()},
              "loss_curve": loss_curve(run)}
    print(json.dumps({k: report[k] for k in ("alignment", "stop")}, indent=1), flush=True)
    steps = available_steps(run) if args.steps == "all" else args.steps.split(",")
    if "teacher" not in skip:
        samples = {name: window_samples(eps, tokenizer, geometry, max(config.data.length_buckets))[:args.max_windows]
                   for name, eps in sets.items()}
        report["teacher_forced"] = {}
        forward = None
        for step in steps:
            model_cfg, params = load_checkpoint_params(run, step)
            cfg = dataclasses.replace(config, model=model_cfg)
            forward = forward or action_forward(model_cfg)
            report["teacher_forced"][step] = {name: teacher_forced(forward, params, s, tokenizer, cfg)
                                              for name, s in samples.items()}
            print(step, json.dumps({n: {k: v for k, v in r.items() if "confusion" not in k}
                                    for n, r in report["teacher_forced"][step].items()}), flush=True)
    if "probe" not in skip:
        model_cfg, params = load_checkpoint_params(run, args.probe_step)
        scene_of = lambda eps: sorted({e.scene_id for e in eps})
        report["wall_probe"] = wall_probe(config, run, model_cfg, params, scene_of(train_eps), scene_of(val_eps),
                                          scenes_dir)
        print("wall_probe", json.dumps(report["wall_probe"]), flush=True)
    results = os.path.join(run, "eval", args.policy)
    if "rollouts" not in skip and os.path.isdir(results):
        report["rollouts"] = rollout_report(config, val_eps, scenes_dir, results, os.path.join(out, "sheets"))
        print("rollouts", json.dumps(report["rollouts"]), flush=True)
    with open(os.path.join(out, "diagnosis.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"wrote {os.path.join(out, 'diagnosis.json')}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.exit(main())
