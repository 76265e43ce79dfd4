"""Pretrain the vision tower on depth before navigation training: a model folder whose tower has learnt to predict
each patch's depth from the training trajectories' frames, and whose projector and LLM are the trainer's own
random initialisation (train.seed), so that `train.init_checkpoint=OUT` changes nothing but the tower.

    python tools/pretrain_vision.py --data runs/medium --out runs/vision_depth [--steps 2000] [key=value ...]
    python tools/learning_curve.py --out runs/curves/depth --data runs/medium --size medium \
        train.init_checkpoint=runs/vision_depth

`quickstart` runs the same pretraining as a stage where its size asks for it (streamvln_jax.train.vision_pretrain,
which says what the target is). This tool also measures the tower on the held-out trajectories: OUT/pretrain.json
holds the R^2 on the val_unseen frames (other scenes) and the same for ridge regression on the patches' mean RGB.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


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


def main(argv=None) -> int:
    from streamvln_jax import quickstart
    from streamvln_jax.text.tokenizer import load_tokenizer
    from streamvln_jax.train.vision_pretrain import pretrain_vision

    args = parse_args(argv)
    if os.path.exists(os.path.join(args.out, "model.yaml")):
        raise SystemExit(f"--out {args.out}: already holds a model; choose another folder")
    size = quickstart.SIZES[args.size]
    config = quickstart._config(argparse.Namespace(config=args.config, seed=args.seed, overrides=args.overrides), size)
    report = pretrain_vision(config, os.path.join(args.data, "trajectories"), args.out,
                             load_tokenizer(os.path.join(args.data, "tokenizer")), args.steps, args.batch,
                             args.learning_rate, os.path.join(args.data, "val_trajectories"), args.frame_stride,
                             args.progress)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.exit(main())
