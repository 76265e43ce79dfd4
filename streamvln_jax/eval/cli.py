"""Evaluate a policy (a checkpoint folder, the oracle or random) on R2R-CE / RxR-CE episodes in GridWorld-CE.

    streamvln-jax eval --policy CHECKPOINT|oracle|random --episodes PATH [--scenes DIR] [--batch B] [--out DIR]
                       [--config YAML] [key=value ...] [--rank R --world-size W] [--video N] [--overwrite]

Writes DIR/results.jsonl (one line per episode: scene, episode id, metrics, steps, actions; resumable),
DIR/provenance.json (what produced the results: a rerun by another producer is refused) and DIR/summary.json,
and prints the summary table. See docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import os

from streamvln_jax.config import DEFAULT_CONFIG_FILE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, help="a checkpoint folder, 'oracle' or 'random'")
    parser.add_argument("--episodes", required=True, help="episode file (R2R-CE json.gz; RxR with {role})")
    parser.add_argument("--scenes", default=None,
                        help="scene folder (default: the 'scenes' folder beside the episodes' 'episodes' folder)")
    parser.add_argument("--sim", default="gridworld",
                        help="simulator, by its registered name (eval.simulators; default gridworld: GridWorld-CE)")
    parser.add_argument("--batch", type=int, default=8, help="episodes per jitted batch")
    parser.add_argument("--out", default="runs/eval", help="output folder (results.jsonl, summary.json, videos/)")
    parser.add_argument("--config", default=None, help=f"YAML config for agent/sim settings (default {DEFAULT_CONFIG_FILE})")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. sim.max_steps=200")
    parser.add_argument("--rank", type=int, default=None, help="this process's shard (default: JAX process index)")
    parser.add_argument("--world-size", type=int, default=None, help="shards (default: JAX process count)")
    parser.add_argument("--video", type=int, default=0, metavar="N", help="write GIFs of this rank's first N episodes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random policy")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N episodes of the file")
    parser.add_argument("--episode-ids", default=None, help="evaluate only these episode ids, comma-separated")
    parser.add_argument("--scene-names", default=None,
                        help="evaluate only these scenes (scan names or scene_ids), comma-separated")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--mesh", action="store_true",
                        help="shard a checkpoint's agent over this process's devices by mesh.* (data x fsdp x "
                             "tensor, as training: e.g. mesh.tensor=2 mesh.fsdp=1); default: one device")
    parser.add_argument("--no-refill", action="store_true",
                        help="fixed batches, each scanned to the step limit (default: a finished row pulls the next "
                             "episode at once)")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds another policy's (or config's, or episode file's) results: move them "
                             "aside to DIR.old-N and start afresh (default: refuse)")
    parser.add_argument("--records-per-call", type=int, default=None,
                        help="refill: episodes recorded per device call, the most a crash loses (default 4 x batch)")


def resolve_rank(rank, world_size) -> tuple[int, int]:
    if rank is None or world_size is None:
        import jax

        rank = jax.process_index() if rank is None else rank
        world_size = jax.process_count() if world_size is None else world_size
    return rank, world_size


def select_episodes(args) -> list:
    """The episodes `args` ask for: the file, then --episode-ids / --scene-names, then --limit; they must have
    goals (a test split cannot be scored)."""
    from streamvln_jax.errors import comma_list
    from streamvln_jax.vlnce.episodes import filter_episodes, load_episodes, require_goals

    episodes = filter_episodes(load_episodes(args.episodes), comma_list(args.episode_ids),
                               comma_list(args.scene_names))
    if args.limit is not None:
        episodes = episodes[: args.limit]
    require_goals(episodes, "streamvln-jax eval")
    return episodes


def without_lanes(config):
    """The fixed scan gives every row one turn per scan step: a row waiting for a window-start lane would end its
    episode short of the step limit. Lanes change the speed, never the actions, so the scan runs without them."""
    import dataclasses
    import sys

    print(f"--no-refill: agent.start_lanes={list(config.agent.start_lanes)} ignored (a fixed scan has no "
          "window-start lanes; the actions are the same)", file=sys.stderr)
    return dataclasses.replace(config, agent=dataclasses.replace(config.agent, start_lanes=()))


def run(args) -> int:
    from streamvln_jax.config import load_config
    from streamvln_jax.errors import UserError
    from streamvln_jax.eval import runner
    from streamvln_jax.eval.simulators import get_simulator

    if args.batch < 1:
        raise UserError(f"--batch must be >= 1, got {args.batch}")
    get_simulator(args.sim)  # an unknown name fails before anything loads
    from streamvln_jax.vlnce.episodes import default_scenes_dir

    config = load_config(args.config or DEFAULT_CONFIG_FILE, args.overrides)
    episodes = select_episodes(args)
    scenes_dir = args.scenes or default_scenes_dir(args.episodes)
    if not os.path.isdir(scenes_dir):
        raise UserError(f"--scenes {scenes_dir}: scene folder not found")
    rank, world_size = resolve_rank(args.rank, args.world_size)
    mesh = None
    if args.mesh:
        from streamvln_jax.sharding import make_mesh

        mesh = make_mesh(config.mesh)
    if not args.no_refill:  # window starts in lanes unless agent.auto_lanes=false (the fixed scan has none)
        from streamvln_jax.agent.lanes import with_default_lanes

        config = with_default_lanes(config, args.batch)
    elif config.agent.start_lanes:
        config = without_lanes(config)
    bundle = runner.build_policy(args.policy, config, args.batch, mesh=mesh)
    options = runner.EvalOptions(out_dir=args.out, batch_size=args.batch, rank=rank, world_size=world_size,
                                 videos=args.video, seed=args.seed, progress=not args.no_progress,
                                 refill=not args.no_refill, sim=args.sim, records_per_call=args.records_per_call,
                                 episodes_file=args.episodes, overwrite=args.overwrite)
    summary = runner.run_eval(bundle, episodes, scenes_dir, options)
    runner.print_summary(summary)
    return 0
