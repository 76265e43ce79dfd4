"""Generate GridWorld-CE scenes and R2R-CE / RxR-CE episode files (with the oracle's gt locations and actions)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output directory (scenes/ and episodes/ are written under it)")
    parser.add_argument("--num-scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--episodes-per-scene", type=int, default=10, help="episodes per scene (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--val-fraction", type=float, default=0.2,
                        help="fraction of scenes held out as val_unseen (default 0.2, at least one scene)")
    parser.add_argument("--geodesic", type=float, nargs=2, default=(5.0, 20.0), metavar=("MIN", "MAX"),
                        help="goal distance range in metres along the shortest path (default 5 20, as R2R)")
    parser.add_argument("--describe-start-turn", action="store_true",
                        help="open an instruction whose start heading is turned away from the path with the turn "
                             "onto it (\"Turn right, walk out of the bedroom, ...\")")
    parser.add_argument("--name-turn-amount", action="store_true",
                        help="with --describe-start-turn: the turn says how far (\"turn slightly left\", \"turn "
                             "right\", \"turn around to the right\": up to 60, 120, 180 degrees)")


def run(args) -> int:
    from streamvln_jax.errors import UserError

    if args.num_scenes < 1 or args.episodes_per_scene < 1:
        raise UserError("--num-scenes and --episodes-per-scene must be at least 1")
    if not 0.0 <= args.val_fraction < 1.0:
        raise UserError(f"--val-fraction must be in [0, 1), got {args.val_fraction}")
    if not 0.5 <= args.geodesic[0] < args.geodesic[1]:
        raise UserError(f"--geodesic MIN MAX needs 0.5 <= MIN < MAX, got {args.geodesic[0]} {args.geodesic[1]}")
    if args.name_turn_amount and not args.describe_start_turn:
        raise UserError("--name-turn-amount names the amount of the described start turn: add --describe-start-turn")
    from streamvln_jax.sim.episodes_gen import make_dataset

    summary = make_dataset(args.out, args.num_scenes, args.episodes_per_scene, args.seed, args.val_fraction,
                           geodesic_range=tuple(args.geodesic), describe_start_turn=args.describe_start_turn,
                           name_turn_amount=args.name_turn_amount)
    print(
        f"wrote {summary['scenes']} scenes, {summary['train']} train and {summary['val_unseen']} val_unseen episodes "
        f"to {args.out} (oracle success {summary['oracle_success']:.3f}, SPL {summary['oracle_spl']:.3f}, "
        f"vocabulary {summary['vocab']} words)"
    )
    return 0
