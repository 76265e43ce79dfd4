"""The vision tower pretrained on depth before navigation training (docs/training.md, "A vision tower pretrained on
depth"): a model folder whose tower has learnt to predict each patch's depth from the training trajectories'
frames, and whose projector and LLM are the trainer's own random initialisation (train.seed), so that
`train.init_checkpoint=OUT` changes nothing but the tower.

The target of a frame is the mean log depth of every patch (the 8x8 grid of the tiny config's 112 px frames and
14 px patches), standardised by the training frames' mean and deviation; a linear head on each patch feature
predicts it, and is dropped afterwards. The depth comes from the trajectories' depth/ folders. OUT/pretrain.json
holds the run's settings and R^2 on the training frames; given held-out trajectories (other scenes), also the
held-out R^2 and the same for ridge regression on the patches' mean RGB (what the pixels alone give a linear
read-out).
"""

from __future__ import annotations

import json
import os
import shutil
import time

import numpy as np

MIN_DEPTH, MAX_DEPTH = 0.1, 10.0  # metres: log depth is clipped to this range
REPORT_FILE = "pretrain.json"


def load_frames(folder: str, size: int, patch: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 frames [N,size,size,3], mean log depth per patch [N, (size/patch)^2]) of a trajectory folder."""
    from streamvln_jax.data.image import preprocess_rgb
    from streamvln_jax.data.trajectories import load_depth, load_frame, load_trajectories
    from streamvln_jax.errors import UserError

    frames, targets = [], []
    for episode in load_trajectories([folder]).episodes:
        depths = load_depth(episode)[::stride]
        if depths.shape[1:] != (size, size):
            raise UserError(f"{episode.name}: depth frames are {depths.shape[1:]}, the model's frames {size}x{size}")
        frames += [preprocess_rgb(load_frame(p), size) for p in episode.frame_paths[::stride]]
        targets += [patch_targets(depth, patch) for depth in depths]
    if not frames:
        raise UserError(f"{folder}: no trajectories")
    return np.stack(frames), np.stack(targets)


def patch_targets(depth_m: np.ndarray, patch: int) -> np.ndarray:
    """[H,W] metres -> the mean clipped log depth of each patch, row-major [(H/p)*(W/p)]."""
    grid = depth_m.shape[0] // patch
    log_depth = np.log(np.clip(depth_m[: grid * patch, : grid * patch], MIN_DEPTH, MAX_DEPTH))
    return log_depth.reshape(grid, patch, grid, patch).mean(axis=(1, 3)).reshape(-1)


def r_squared(prediction: np.ndarray, target: np.ndarray) -> float:
    return float(1.0 - np.mean((prediction - target) ** 2) / np.var(target))


def rgb_ridge_r_squared(train: tuple, val: tuple, patch: int, alpha: float = 1.0) -> float:
    """Held-out R^2 of ridge regression from a patch's mean RGB (and a bias) to its standardised target."""
    def features(frames):
        n, s = frames.shape[:2]
        g = s // patch
        mean = frames[:, : g * patch, : g * patch].reshape(n, g, patch, g, patch, 3).mean(axis=(2, 4)) / 255.0
        x = mean.reshape(-1, 3)
        return np.c_[x, np.ones(len(x))]

    x, y = features(train[0]), train[1].reshape(-1)
    weights = np.linalg.solve(x.T @ x + alpha * np.eye(x.shape[1]), x.T @ y)
    return r_squared(features(val[0]) @ weights, val[1].reshape(-1))


def pretrain(config, train: tuple, val: tuple | None, steps: int, batch: int, learning_rate: float, seed: int,
             progress: bool = True):
    """(params with the pretrained tower, report): AdamW with a warm-up + cosine on the tower and a linear head."""
    import jax
    import jax.numpy as jnp
    import optax
    from tqdm import tqdm

    from streamvln_jax.model.llava import normalize_pixels
    from streamvln_jax.model.params import host_init_params
    from streamvln_jax.model.siglip import vision_tower

    params = host_init_params(config.model, seed, "float32")
    width = config.model.vision.hidden_size
    trainable = {"vision": params["vision"], "head": {"kernel": jnp.zeros((width,)), "bias": jnp.zeros(())}}

    def predict(p, pixels):
        feats = vision_tower(config.model, {"vision": p["vision"]}, normalize_pixels(pixels))
        return feats @ p["head"]["kernel"] + p["head"]["bias"]

    def loss_fn(p, pixels, target):
        return jnp.mean((predict(p, pixels) - target) ** 2)

    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(1, steps // 20), steps, learning_rate / 10)
    optimizer = optax.adamw(schedule, weight_decay=0.0)

    @jax.jit
    def step(p, opt_state, pixels, target):
        loss, grads = jax.value_and_grad(loss_fn)(p, pixels, target)
        updates, opt_state = optimizer.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, loss

    predict_jit = jax.jit(predict)

    def evaluate(p, frames, target):
        out = np.concatenate([np.asarray(predict_jit(p, frames[i: i + 256])) for i in range(0, len(frames), 256)])
        return r_squared(out, target)

    rng = np.random.default_rng(seed)
    opt_state = optimizer.init(trainable)
    began = time.perf_counter()
    losses = []
    for _ in tqdm(range(steps), desc="pretrain vision", unit="step", disable=not progress):
        pick = rng.integers(len(train[0]), size=batch)
        trainable, opt_state, loss = step(trainable, opt_state, train[0][pick], train[1][pick])
        losses.append(float(loss))
    report = {"train_r2": evaluate(trainable, train[0][:4096], train[1][:4096]),
              "final_loss": float(np.mean(losses[-100:])), "seconds": round(time.perf_counter() - began, 1)}
    if val is not None:
        report["val_r2"] = evaluate(trainable, *val)
    params["vision"] = jax.tree.map(np.asarray, trainable["vision"])
    return params, report


def pretrain_vision(config, trajectories: str, out: str, tokenizer, steps: int, batch: int = 64,
                    learning_rate: float = 1e-3, val_trajectories: str | None = None, frame_stride: int = 1,
                    progress: bool = True) -> dict:
    """Write the model folder OUT (through OUT.partial, so a killed run leaves no folder that looks whole) and
    return its report. The projector and LLM are the initialisation of config.train.seed."""
    from streamvln_jax.model import save_pretrained

    vision = config.model.vision
    train = load_frames(trajectories, vision.image_size, vision.patch_size, frame_stride)
    val = load_frames(val_trajectories, vision.image_size, vision.patch_size) if val_trajectories else None
    mean, std = float(train[1].mean()), float(train[1].std())
    train = (train[0], (train[1] - mean) / std)
    val = (val[0], (val[1] - mean) / std) if val is not None else None
    params, report = pretrain(config, train, val, steps, batch, learning_rate, config.train.seed, progress)
    if val is not None:
        report["rgb_ridge_val_r2"] = rgb_ridge_r_squared(train, val, vision.patch_size)
        report["val_frames"] = len(val[0])
    report.update(train_frames=len(train[0]), target_mean=mean, target_std=std, steps=steps, batch=batch,
                  learning_rate=learning_rate, seed=config.train.seed, trajectories=os.path.abspath(trajectories))
    partial = out.rstrip(os.sep) + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    save_pretrained(partial, config.model, params)
    tokenizer.save_pretrained(partial)
    with open(os.path.join(partial, REPORT_FILE), "w") as f:
        json.dump(report, f, indent=1)
    os.replace(partial, out)
    return report
