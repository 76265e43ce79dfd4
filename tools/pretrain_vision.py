"""Pretrain the vision tower on depth before navigation training: a model folder whose tower has learnt to predict
each patch's depth from the training trajectories' frames, and whose projector and LLM are the trainer's own
random initialisation (train.seed), so that `train.init_checkpoint=OUT` changes nothing but the tower.

    python tools/pretrain_vision.py --data runs/medium --out runs/vision_depth [--steps 2000] [key=value ...]
    python tools/learning_curve.py --out runs/curves/depth --data runs/medium --size medium \
        train.init_checkpoint=runs/vision_depth

The target of a frame is the mean log depth of every patch (the 8x8 grid of the tiny config's 112 px frames and
14 px patches), standardised by the training frames' mean and deviation; a linear head on each patch feature
predicts it, and is dropped afterwards. The depth comes from the trajectories' depth/ folders. OUT/pretrain.json
holds the held-out R^2 on the val_unseen trajectories' frames (other scenes), the same for ridge regression on
the patches' mean RGB (what the pixels alone give a linear read-out), and the run's settings.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

MIN_DEPTH, MAX_DEPTH = 0.1, 10.0  # metres: log depth is clipped to this range


def parse_args(argv=None) -> argparse.Namespace:
    from streamvln_jax.quickstart import SIZES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True,
                        help="a data root with trajectories/ and val_trajectories/ (a learning curve's --data)")
    parser.add_argument("--out", required=True, help="the model folder to write")
    parser.add_argument("--size", choices=sorted(SIZES), default="medium", help="the quickstart size's config")
    parser.add_argument("--config", default=None, help="model config (default: the quickstart's)")
    parser.add_argument("--seed", type=int, default=0, help="train.seed of the navigation run (its random init)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=64, help="frames a step")
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--frame-stride", type=int, default=1, help="use every k-th frame of each trajectory")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    return parser.parse_args(argv)


def load_frames(folder: str, size: int, patch: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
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


def pretrain(config, train: tuple, val: tuple, steps: int, batch: int, learning_rate: float, seed: int,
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
              "val_r2": evaluate(trainable, *val), "final_loss": float(np.mean(losses[-100:])),
              "seconds": round(time.perf_counter() - began, 1)}
    params["vision"] = jax.tree.map(np.asarray, trainable["vision"])
    return params, report


def main(argv=None) -> int:
    from streamvln_jax import quickstart
    from streamvln_jax.model import save_pretrained
    from streamvln_jax.text.tokenizer import load_tokenizer

    args = parse_args(argv)
    if os.path.exists(os.path.join(args.out, "model.yaml")):
        raise SystemExit(f"--out {args.out}: already holds a model; choose another folder")
    size = quickstart.SIZES[args.size]
    config = quickstart._config(argparse.Namespace(config=args.config, seed=args.seed, overrides=args.overrides), size)
    vision = config.model.vision
    train = load_frames(os.path.join(args.data, "trajectories"), vision.image_size, vision.patch_size, args.frame_stride)
    val = load_frames(os.path.join(args.data, "val_trajectories"), vision.image_size, vision.patch_size, 1)
    mean, std = float(train[1].mean()), float(train[1].std())
    train, val = (train[0], (train[1] - mean) / std), (val[0], (val[1] - mean) / std)
    params, report = pretrain(config, train, val, args.steps, args.batch, args.learning_rate, config.train.seed,
                              progress=args.progress)
    report.update(rgb_ridge_val_r2=rgb_ridge_r_squared(train, val, vision.patch_size), train_frames=len(train[0]),
                  val_frames=len(val[0]), target_mean=mean, target_std=std, steps=args.steps, batch=args.batch,
                  learning_rate=args.learning_rate, seed=config.train.seed, data=os.path.abspath(args.data))
    save_pretrained(args.out, config.model, params)
    load_tokenizer(os.path.join(args.data, "tokenizer")).save_pretrained(args.out)
    with open(os.path.join(args.out, "pretrain.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.exit(main())
