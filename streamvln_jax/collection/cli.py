"""Collect oracle or DAgger trajectories in the StreamVLN trajectory format, with depth and poses.

    streamvln-jax collect --episodes PATH --out DIR [--scenes DIR] [--policy oracle|CHECKPOINT --beta B]
                          [--noise P] [--seed S] [--config YAML] [key=value ...]

Writes DIR/annotations.json + DIR/images/<scene>_<dataset>_<id:06d>/{rgb/NNN.jpg, depth/NNN.png, poses.npy}
(docs/data_format.md), which the training pipeline reads unchanged. Frames are rendered at the config's
sim.height x sim.width (configs/tiny.yaml: 112x112; `sim.height=480 sim.width=640` gives the release's 640x480).
`--noise P` (DART-style perturbations): with probability P before each later turn, one random action (FORWARD,
LEFT or RIGHT) is executed four times and not recorded, so the next frame shows an off-path or wall-facing state
and the recorded turn is the expert's recovery from it.

Resumable and never rewriting what a folder holds: see `streamvln_jax.collection.collect`.
"""

from __future__ import annotations

import argparse
import os

from streamvln_jax.config import DEFAULT_CONFIG_FILE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", required=True, help="episode file (R2R-CE json.gz)")
    parser.add_argument("--out", required=True, help="trajectory folder to write (annotations.json + images/)")
    parser.add_argument("--scenes", default=None, help="scene folder (default: beside the episodes folder)")
    parser.add_argument("--policy", default="oracle", help="'oracle' (expert only) or a checkpoint folder (DAgger)")
    parser.add_argument("--beta", type=float, default=0.5,
                        help="DAgger: probability that the expert drives a turn of 4 actions (the policy drives "
                             "with 1-beta); ignored for --policy oracle")
    parser.add_argument("--noise", type=float, default=0.0,
                        help="probability that an unrecorded random action x4 precedes a turn (the expert recovers)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the beta and noise draws")
    parser.add_argument("--dataset", default="gridworld", help="dataset name in the video folder names")
    parser.add_argument("--config", default=None, help=f"YAML config (default {DEFAULT_CONFIG_FILE})")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    parser.add_argument("--limit", type=int, default=None, help="only the first N episodes")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds another policy's or settings' (or episode file's) trajectories: move "
                             "them aside to OUT.old-N and start afresh (default: refuse)")
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from streamvln_jax.collection.collect import collect
    from streamvln_jax.collection.episode import MAX_ACTIONS
    from streamvln_jax.config import load_config
    from streamvln_jax.errors import UserError
    from streamvln_jax.vlnce.episodes import default_scenes_dir, load_episodes

    config = load_config(args.config or DEFAULT_CONFIG_FILE, args.overrides)
    episodes = load_episodes(args.episodes)[: args.limit]
    scenes_dir = args.scenes or default_scenes_dir(args.episodes)
    if not os.path.isdir(scenes_dir):
        raise UserError(f"--scenes {scenes_dir}: scene folder not found")
    beta = 1.0 if args.policy == "oracle" else args.beta
    stats = collect(episodes, scenes_dir, args.out, config, args.policy, beta, args.seed, args.dataset,
                    progress=not args.no_progress, noise=args.noise, episodes_file=args.episodes,
                    overwrite=args.overwrite)
    print(f"wrote {stats.written} trajectories to {args.out} (skipped {stats.skipped_long} over {MAX_ACTIONS} "
          f"actions or without STOP; {stats.already_done} already there; turns driven by the expert "
          f"{stats.expert_turns}, by the policy {stats.policy_turns}; {stats.perturbations} random perturbations)")
    return 0
