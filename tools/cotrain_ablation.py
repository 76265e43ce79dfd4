"""The co-training ablation of the quickstart (docs/training.md, "Co-training"): nav only vs nav + GridWorld-QA.

    python tools/cotrain_ablation.py step-cost --run runs/cot [--blocks 6 --steps 10]
    python tools/cotrain_ablation.py probe runs/nav runs/cot runs/cot_time [--val DIR]

step-cost: the wall time of a nav-only training step and of a mixture step (the quickstart's config, batch 8, the
run's oracle trajectories and GridWorld-QA: a `quickstart --cotrain` folder), each with its own input pipeline,
train step and state, measured in alternating blocks in this one process, so the machine's load falls on both.
A block's steps include fetching the batch; a step that compiled a new shape is left out (counted). Prints the
median ratio t_mix / t_nav over the blocks and the mixture's step count at the time of 420 nav-only steps.

probe: for each quickstart folder, the trained model's evaluation row (its quickstart.json), its teacher-forced
first-of-turn accuracy on the oracle's val_unseen trajectories (held-out scenes; collected once into --val,
default FIRST_RUN/val_trajectories) and its frame-swap sensitivity on those windows (streamvln_jax.train.probes).
Prints a Markdown table and writes it to the first run's folder as cotrain_ablation.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

NAV_STEPS = 420  # the quickstart's default


def _quickstart_config(steps: int):
    from streamvln_jax import quickstart

    size = dict(quickstart.SIZES["default"])
    config = quickstart._config(argparse.Namespace(config=None, seed=0, overrides=[]), size)
    return quickstart._round_config(config, steps, None)


def _trainer(config, tokenizer, folders):
    """(next-batch fn, step fn, state) of one training config, as the quickstart trains it."""
    from streamvln_jax import sharding as shd
    from streamvln_jax.data.pipeline import make_train_pipeline
    from streamvln_jax.train import optimizer as opt_lib
    from streamvln_jax.train import step as step_lib
    from streamvln_jax.train.trainer import weighted_tokens

    pipeline = make_train_pipeline(config, tokenizer, folders, batch_size=config.train.batch_size,
                                   seed=config.data.seed)
    mesh = shd.make_mesh(config.mesh, None)
    optimizer = opt_lib.make_optimizer(config.train, config.train.steps, config.model)
    shardings = step_lib.state_shardings(config, mesh, optimizer)
    sources = max(1, len(pipeline.source_names))
    fn = step_lib.make_train_step(config, mesh, optimizer, config.train.steps, shardings,
                                  weighted_tokens=weighted_tokens(config, tokenizer), num_sources=sources)
    iterator = iter(pipeline.dataset)
    state = step_lib.init_state(config, mesh, optimizer, shardings=shardings)

    def next_batch():
        return shd.global_batch(mesh, step_lib.select_batch(next(iterator), sources))

    return next_batch, fn, state


def step_cost(args) -> int:
    import jax

    from streamvln_jax import quickstart
    from streamvln_jax.text.tokenizer import load_tokenizer

    run = os.path.abspath(args.run)
    tokenizer = load_tokenizer(os.path.join(run, "tokenizer"))
    folders = [os.path.join(run, "trajectories")]
    config = _quickstart_config(NAV_STEPS)
    runs = {"nav": _trainer(config, tokenizer, folders),
            "mix": _trainer(quickstart.cotrain_config(config, folders, os.path.join(run, "gridworld_qa")),
                            tokenizer, [])}
    states = {name: r[2] for name, r in runs.items()}
    seconds = {name: [] for name in runs}
    compiled = {name: 0 for name in runs}

    def block(name, steps, record):
        next_batch, fn, _ = runs[name]
        kept, total = 0, 0.0
        for _ in range(steps):
            began, cache = time.perf_counter(), fn._cache_size()
            states[name], metrics = fn(states[name], next_batch())
            jax.block_until_ready(metrics)
            if fn._cache_size() != cache:  # a new batch shape compiled: not a steady-state step
                compiled[name] += record
                continue
            kept, total = kept + 1, total + time.perf_counter() - began
        if record and kept:
            seconds[name].append(total / kept)

    for name in runs:  # warm-up: the first shapes compile
        block(name, args.steps, record=False)
    for b in range(args.blocks):
        for name in (("nav", "mix") if b % 2 == 0 else ("mix", "nav")):
            block(name, args.steps, record=True)
    ratios = [m / n for m, n in zip(seconds["mix"], seconds["nav"])]
    ratio = statistics.median(ratios)
    result = {"nav_step_s": statistics.median(seconds["nav"]), "mix_step_s": statistics.median(seconds["mix"]),
              "ratio_mix_over_nav": ratio, "block_ratios": ratios, "compiles_left_out": compiled,
              "mix_steps_at_time_of_420_nav": round(NAV_STEPS / ratio)}
    print(json.dumps(result, indent=1))
    return 0


def _val_trajectories(first_run: str, folder: str | None, config) -> str:
    from streamvln_jax import quickstart

    folder = folder or os.path.join(first_run, "val_trajectories")
    _, val_eps = quickstart._episodes(os.path.join(first_run, "data"))
    quickstart._collect(val_eps, os.path.join(first_run, "data", "scenes"), folder, config)
    return folder


def probe(args) -> int:
    from streamvln_jax.data.pipeline import geometry_from_config
    from streamvln_jax.data.trajectories import load_trajectories
    from streamvln_jax.model import load_pretrained
    from streamvln_jax.text.tokenizer import load_tokenizer
    from streamvln_jax.train import probes

    config = _quickstart_config(NAV_STEPS)
    first = os.path.abspath(args.runs[0])
    tokenizer = load_tokenizer(os.path.join(first, "tokenizer"))
    val = _val_trajectories(first, args.val, config)
    samples = probes.window_samples(load_trajectories([val]).episodes, tokenizer, geometry_from_config(config),
                                    max(config.data.length_buckets))
    lines = ["| run | steps | NE (m) | SR (%) | OS (%) | SPL (%) | nDTW (%) | first-of-turn acc. (%) | "
             "frame-swap sensitivity (%) |", "|" + "---|" * 9]
    for run in args.runs:
        with open(os.path.join(run, "quickstart.json")) as f:
            report = json.load(f)
        row = next(r for r in report["rows"] if r["policy"] == "trained model")
        model_cfg, params = load_pretrained(os.path.join(run, "train"), "float32")
        cfg = dataclasses.replace(config, model=model_cfg)
        forward = probes.action_forward(model_cfg)
        tf = probes.teacher_forced(forward, params, samples, tokenizer, cfg)
        swap = probes.frame_swap_sensitivity(forward, params, samples, tokenizer, cfg)
        lines.append(f"| {os.path.basename(os.path.normpath(run))}{' (+QA)' if report['cotrain'] else ''} | "
                     f"{sum(report['rounds'])} | {row['distance_to_goal']:.2f} | {100 * row['success']:.1f} | "
                     f"{100 * row['oracle_success']:.1f} | {100 * row['spl']:.1f} | {100 * row['ndtw']:.1f} | "
                     f"{100 * tf['first_of_turn_accuracy']:.1f} | {100 * swap['sensitivity']:.1f} |")
    table = "\n".join(lines)
    print(f"{len(samples)} val_unseen windows\n{table}")
    with open(os.path.join(first, "cotrain_ablation.md"), "w") as f:
        f.write(table + "\n")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    cost = sub.add_parser("step-cost", help="alternating per-step cost: nav-only vs the mixture")
    cost.add_argument("--run", required=True, help="a quickstart --cotrain folder (trajectories, gridworld_qa)")
    cost.add_argument("--blocks", type=int, default=6, help="timed blocks per kind, alternating")
    cost.add_argument("--steps", type=int, default=10, help="steps per block")
    pr = sub.add_parser("probe", help="eval row, first-of-turn accuracy and frame-swap sensitivity per run")
    pr.add_argument("runs", nargs="+", help="quickstart --out folders")
    pr.add_argument("--val", default=None, help="folder of the val_unseen oracle trajectories")
    args = parser.parse_args(argv)
    return step_cost(args) if args.mode == "step-cost" else probe(args)


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    raise SystemExit(main())
