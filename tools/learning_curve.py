"""How a recipe learns to navigate: train it to N steps and measure it on held-out scenes at chosen steps.

    python tools/learning_curve.py --out runs/curves/default --steps 4000 --eval-at 420,1000,2000,3000,4000 \
        [--size medium] [--data runs/quickstart] [--noise 0.3] [--dagger MODEL_DIR --beta 0.5] [--cotrain] \
        [--scenes 24 --episodes 12] [key=value ...]
    python tools/learning_curve.py --out runs/curves/cross --data runs/curves/other/data_root \
        --measure runs/curves/default/models/step_4000
    python tools/learning_curve.py --plot runs/curves/default runs/curves/other --png docs/curves.png
    python tools/learning_curve.py --compare runs/curves/one runs/curves/other

The recipe is a quickstart size's (--size: its data sizes and its config) with `train.steps=N`: one
warm-up + cosine schedule over all N steps, so the points are checkpoints of one run, not separate runs. The data
come from `--data` (a quickstart --out folder: scenes, tokenizer, oracle trajectories) or are made in OUT/data as
the quickstart makes them. At every step of --eval-at (a multiple of train.checkpoint_every, 20 here) the tool
writes the checkpoint's model to OUT/models/step_<s> and measures, on the val_unseen episodes (scenes no training
episode uses):

* NE, SR, OS, SPL, nDTW of the jitted evaluation (OUT/eval/step_<s>, the quickstart's settings);
* teacher-forced first-of-turn accuracy and per-action recall on the oracle's val_unseen trajectories and on
  the training trajectories (streamvln_jax.train.probes);
* frame-swap sensitivity on the val_unseen windows: the share of first-of-turn choices that change when two
  windows trade their frames (about 0: the model ignores its pictures).

A curve can continue a model: `train.init_checkpoint=MODEL_DIR` starts from its weights (with a fresh AdamW state
and schedule; lower rates and `train.warmup_ratio=0` are what `quickstart --continue-lr` does for a later round),
and `--dagger MODEL_DIR --beta B` adds the DAgger trajectories that model collects on the train episodes.
`--cotrain` trains on the navigation windows and GridWorld-QA about the training trajectories (made once in the
data folder), in the proportional mixture of `quickstart --cotrain`.

`--measure MODEL_DIR` trains nothing: it measures that model on the recipe's held-out episodes and appends a row
to OUT/measured.md, so that models of recipes with different held-out sets can be compared on one of them.

Each point is one line of OUT/curve.jsonl, with the training wall time so far. OUT/curve.md is the table, and a
second one of SR by start heading (facing the reference path's first segment, within 30 degrees, or turned away
from it, so that the oracle turns first) and by goal distance (below the held-out median geodesic or not), with
how often a turned-away start opens with the oracle's turn and how far the model turns then.
OUT/curve.png plots SR and first-of-turn accuracy against steps and against training time. `--compare A B`
pairs two curves on the same held-out episodes at the steps both measured: the episodes both, one or neither
reach, and McNemar's exact p. Everything resumes:
a killed run continues from its last checkpoint and skips the points it has. Run it in the background:
`nohup python tools/learning_curve.py ... > OUT.log 2>&1 &`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

CHECKPOINT_EVERY = 20


def parse_args(argv=None) -> argparse.Namespace:
    from streamvln_jax.quickstart import SIZES, add_start_turn_arguments

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", help="the curve's folder")
    parser.add_argument("--steps", type=int, default=4000, help="the schedule's length")
    parser.add_argument("--eval-at", default="420,1000,2000,3000,4000", help="comma-separated steps to measure")
    parser.add_argument("--data", default=None, help="a quickstart --out folder to take data from")
    parser.add_argument("--size", choices=sorted(SIZES), default="default",
                        help="the quickstart size whose recipe this is: its data sizes and config (default: default)")
    parser.add_argument("--scenes", type=int, default=None, help="scenes to make when --data is not given "
                        "(default: the size's)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per scene when --data is not given "
                        "(default: the size's)")
    add_start_turn_arguments(parser, when="when --data is not given: ")
    parser.add_argument("--noise", type=float, default=0.0,
                        help="also train on a noise-injected oracle collection with this share of perturbed turns")
    parser.add_argument("--dagger", default=None, metavar="MODEL_DIR",
                        help="also train on DAgger trajectories of the train episodes collected with this model")
    parser.add_argument("--beta", type=float, default=0.5, help="with --dagger: the expert's share of turns")
    parser.add_argument("--cotrain", action="store_true",
                        help="co-train on the navigation windows + GridWorld-QA about the training trajectories")
    parser.add_argument("--config", default=None, help="model/training config (default: the quickstart's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-windows", type=int, default=400, help="teacher forcing on the first N train windows")
    parser.add_argument("--measure", default=None, metavar="MODEL_DIR",
                        help="train nothing: measure this model folder on the recipe's held-out episodes "
                             "(OUT/measured.md), e.g. another recipe's model on this recipe's held-out set")
    parser.add_argument("--plot", nargs="+", metavar="CURVE_DIR", help="only plot these curves together")
    parser.add_argument("--png", default=None, help="with --plot: the picture's path")
    parser.add_argument("--compare", nargs=2, metavar=("CURVE_A", "CURVE_B"),
                        help="only pair two curves' evaluations on the same held-out episodes, step by step")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides of the recipe")
    args = parser.parse_args(argv)
    if not (args.plot or args.compare or args.out):
        parser.error("--out is required (or --plot, or --compare)")
    if (args.start_turn is not None or args.turn_amount is not None) and args.data:
        parser.error("--[no-]start-turn and --turn-amount shape the data this tool makes; with --data the folder's "
                     "episodes decide")
    if args.turn_amount and not (SIZES[args.size]["start_turn"] if args.start_turn is None else args.start_turn):
        parser.error("--turn-amount names the amount of the named start turn: add --start-turn")
    return args


def recipe_size(args) -> dict:
    """The quickstart size of the recipe (with --[no-]start-turn and --[no-]turn-amount), one round of --steps and
    the data sizes of --scenes/--episodes."""
    from streamvln_jax import quickstart

    size = dict(quickstart._size(argparse.Namespace(size=args.size, start_turn=args.start_turn,
                                                    turn_amount=args.turn_amount)), rounds=(args.steps,))
    for key in ("scenes", "episodes"):
        if getattr(args, key) is not None:
            size[key] = getattr(args, key)
    return size


def recipe_config(args):
    from streamvln_jax import quickstart

    overrides = [*args.overrides, f"train.steps={args.steps}", f"train.checkpoint_every={CHECKPOINT_EVERY}",
                 "train.keep_checkpoints=2"]
    return quickstart._config(argparse.Namespace(config=args.config, seed=args.seed, overrides=overrides),
                              recipe_size(args))


def prepare_data(args, config, out: str) -> dict:
    """Folders of the recipe: scenes, tokenizer, train/val episodes, training trajectories, val trajectories."""
    from streamvln_jax import quickstart

    root = os.path.abspath(args.data) if args.data else os.path.join(out, "data_root")
    data_dir = os.path.join(root, "data")
    if not args.data:
        quickstart._make_data(data_dir, recipe_size(args), args.seed)
    tokenizer = quickstart._tokenizer(os.path.join(root, "tokenizer"), config)
    train_eps, val_eps = quickstart._episodes(data_dir)
    scenes = os.path.join(data_dir, "scenes")
    folders = [os.path.join(root, "trajectories")]
    quickstart._collect(train_eps, scenes, folders[0], config)
    if args.noise > 0:
        folders.append(os.path.join(out, f"noisy_{args.noise:g}"))
        quickstart._collect(train_eps, scenes, folders[-1], config, noise=args.noise, seed=args.seed)
    if args.dagger:
        folders.append(os.path.join(out, f"dagger_b{args.beta:g}"))
        quickstart._collect(train_eps, scenes, folders[-1], config, policy=os.path.abspath(args.dagger),
                            beta=args.beta, seed=args.seed + 1)  # the seed of the quickstart's round 1
    qa = os.path.join(root, "gridworld_qa") if args.cotrain else None
    if qa:
        quickstart._make_qa(folders[0], scenes, qa, config)
    val_trajectories = os.path.join(root, "val_trajectories")
    quickstart._collect(val_eps, scenes, val_trajectories, config)
    return {"tokenizer": tokenizer, "train_episodes": train_eps, "val_episodes": val_eps, "scenes": scenes,
            "folders": folders, "qa": qa, "val_trajectories": val_trajectories}


def train_to(config, data: dict, out: str, step: int) -> float:
    """Train (resuming) up to `step`; the seconds this call spent."""
    from streamvln_jax.quickstart import train_pipeline
    from streamvln_jax.train.trainer import RunOptions, run_training

    began = time.perf_counter()
    config, pipeline = train_pipeline(config, data["folders"], data["tokenizer"], data["qa"])
    run_training(config, lambda: iter(pipeline.dataset), os.path.join(out, "train"),
                 RunOptions(total_steps=config.train.steps, stop_after=step, progress=False), data["tokenizer"])
    return time.perf_counter() - began


def export_step(config, data: dict, out: str, step: int) -> str:
    """OUT/models/step_<s>: the checkpoint's params as a model folder that eval and serve load."""
    import orbax.checkpoint as ocp

    from streamvln_jax.model import save_pretrained

    folder = os.path.join(out, "models", f"step_{step}")
    if os.path.exists(os.path.join(folder, "model.yaml")):
        return folder
    manager = ocp.CheckpointManager(os.path.join(out, "train", "checkpoints"), item_names=("state",))
    try:
        restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    finally:
        manager.close()
    save_pretrained(folder, config.model, restored["state"]["params"])
    data["tokenizer"].save_pretrained(folder)
    return folder


def measure(config, data: dict, model_dir: str, eval_dir: str, train_windows: int, samples: dict) -> dict:
    """The model's jitted evaluation (written to eval_dir) and its teacher-forced probes."""
    from streamvln_jax.eval.runner import EvalOptions, build_policy, run_eval
    from streamvln_jax.model import load_pretrained
    from streamvln_jax.train import probes

    os.makedirs(eval_dir, exist_ok=True)
    summary = run_eval(build_policy(model_dir, config, batch_size=8), data["val_episodes"], data["scenes"],
                       EvalOptions(out_dir=eval_dir, batch_size=8, progress=False))
    model_cfg, params = load_pretrained(model_dir, "float32")
    cfg = dataclasses.replace(config, model=model_cfg)
    forward = probes.action_forward(model_cfg)
    val = probes.teacher_forced(forward, params, samples["val"], data["tokenizer"], cfg)
    train = probes.teacher_forced(forward, params, samples["train"][:train_windows], data["tokenizer"], cfg)
    swap = probes.frame_swap_sensitivity(forward, params, samples["val"], data["tokenizer"], cfg)
    return {**{k: summary.get(k) for k in ("distance_to_goal", "success", "oracle_success", "spl", "ndtw", "episodes")},
            "val_first_of_turn_accuracy": val["first_of_turn_accuracy"],
            "val_first_of_turn_recall": val["first_of_turn_recall"],
            "train_first_of_turn_accuracy": train["first_of_turn_accuracy"],
            "train_first_of_turn_recall": train["first_of_turn_recall"],
            "val_ce_action_tokens": val["ce_action_tokens"], "frame_swap_sensitivity": swap["sensitivity"]}


def window_sets(config, data: dict) -> dict:
    from streamvln_jax.data.pipeline import geometry_from_config
    from streamvln_jax.data.trajectories import load_trajectories
    from streamvln_jax.train.probes import window_samples

    geometry, longest = geometry_from_config(config), max(config.data.length_buckets)
    return {"val": window_samples(load_trajectories([data["val_trajectories"]]).episodes, data["tokenizer"],
                                  geometry, longest),
            "train": window_samples(load_trajectories([data["folders"][0]]).episodes, data["tokenizer"],
                                    geometry, longest)}


def read_rows(out: str) -> list[dict]:
    path = os.path.join(out, "curve.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


METRICS_HEADER = ("NE (m) | SR (%) | OS (%) | SPL (%) | first-of-turn acc. val / train | "
                  "recall val STOP / FWD / LEFT / RIGHT | frame-swap sensitivity |")


def metric_cells(r: dict) -> str:
    recall = " / ".join("-" if v is None else f"{v:.2f}" for v in r["val_first_of_turn_recall"].values())
    return (f"{r['distance_to_goal']:.2f} | {100 * r['success']:.1f} | {100 * r['oracle_success']:.1f} | "
            f"{100 * r['spl']:.1f} | {r['val_first_of_turn_accuracy']:.3f} / {r['train_first_of_turn_accuracy']:.3f}"
            f" | {recall} | {r['frame_swap_sensitivity']:.3f} |")


def format_table(rows: list[dict]) -> str:
    lines = ["| step | train min | " + METRICS_HEADER, "|" + "---|" * 9]
    lines += [f"| {r['step']} | {r['train_seconds'] / 60:.1f} | " + metric_cells(r) for r in rows]
    return "\n".join(lines)


def turned_away(episode) -> bool:
    """Whether the start heading is more than START_TURN_DEGREES from the reference path's first segment (the
    oracle turns before it walks)."""
    from streamvln_jax.sim.episodes_gen import START_TURN_DEGREES, start_offset
    from streamvln_jax.sim.geometry import quaternion_to_yaw

    first_segment_xz = np.asarray(episode.reference_path[:2])[:, [0, 2]]
    offset = start_offset(quaternion_to_yaw(episode.start_rotation), first_segment_xz)
    return abs(math.degrees(offset)) > START_TURN_DEGREES


def success_breakdown(records: list[dict], episodes) -> dict:
    """[successes, episodes] of an evaluation by start heading (facing the path's first segment or turned away
    from it) and by goal distance (geodesic below the held-out episodes' median, or not)."""
    by_id = {e.episode_id: e for e in episodes}
    median = float(np.median([e.geodesic_distance for e in episodes]))
    near, far = f"goal < {median:.1f} m", f"goal >= {median:.1f} m"
    groups = {"facing the path": [0, 0], "turned away": [0, 0], near: [0, 0], far: [0, 0]}
    for record in records:
        episode = by_id[record["episode_id"]]
        heading = "turned away" if turned_away(episode) else "facing the path"
        distance = near if episode.geodesic_distance < median else far
        for name in (heading, distance):
            groups[name][0] += int(record["metrics"]["success"])
            groups[name][1] += 1
    return groups


def leading_turns(actions: list[int]) -> tuple[int, int]:
    """(the first action, how many times it opens the sequence) when it is a turn (2 LEFT, 3 RIGHT); (0, 0) else."""
    if not actions or actions[0] not in (2, 3):
        return 0, 0
    return actions[0], next((i for i, a in enumerate(actions) if a != actions[0]), len(actions))


# The oracle's opening turns of 15 degrees, grouped: a start heading up to 60, 120 and 180 degrees from the path.
OPENING_TURN_BINS = ((1, 4), (5, 8), (9, 12))


def start_turns(records: list[dict], episodes) -> dict:
    """Of the evaluated turned-away starts: how many the model opens by turning the oracle's way (the episodes'
    gt_actions); on those the mean count of that opening turn, the model's and the oracle's, and the model's by
    the oracle's count (OPENING_TURN_BINS; None where no start falls)."""
    by_id = {e.episode_id: e for e in episodes}
    same_way, model_turns, oracle_turns = 0, 0, 0
    by_bin = {f"{lo}-{hi}": [] for lo, hi in OPENING_TURN_BINS}
    turned = [(r, by_id[r["episode_id"]]) for r in records if turned_away(by_id[r["episode_id"]])]
    for record, episode in turned:
        (model_side, model_count), (oracle_side, oracle_count) = (leading_turns(record["actions"]),
                                                                  leading_turns(episode.gt_actions))
        if oracle_side and model_side == oracle_side:
            same_way, model_turns, oracle_turns = same_way + 1, model_turns + model_count, oracle_turns + oracle_count
            for lo, hi in OPENING_TURN_BINS:
                if lo <= oracle_count <= hi:
                    by_bin[f"{lo}-{hi}"].append(model_count)
    return {"turned_away": len(turned), "same_way": same_way,
            "opening_turns": (model_turns / max(same_way, 1), oracle_turns / max(same_way, 1)),
            "model_turns_by_oracle_turns": {k: float(np.mean(v)) if v else None for k, v in by_bin.items()}}


def format_breakdown(out: str, steps: list[int], episodes) -> str:
    """SR (successes / episodes) of each measured step's evaluation by start heading and goal distance, and how the
    model opens its turned-away starts."""
    from streamvln_jax.vlnce.results import read_results

    lines = []
    for step in steps:
        records = read_results(os.path.join(out, "eval", f"step_{step}"))
        groups, turns = success_breakdown(records, episodes), start_turns(records, episodes)
        if not lines:
            bins = " / ".join(turns["model_turns_by_oracle_turns"])
            lines = ["| step | " + " | ".join(f"SR {n}" for n in groups) + " | turned away: opens with the oracle's "
                     f"turn | its opening turns, model / oracle | the model's where the oracle's are {bins} |",
                     "|" + "---|" * (len(groups) + 4)]
        cells = [f"{100 * k / max(n, 1):.1f} ({k} / {n})" for k, n in groups.values()]
        cells += [f"{turns['same_way']} / {turns['turned_away']}", "%.1f / %.1f" % turns["opening_turns"],
                  " / ".join("-" if v is None else f"{v:.1f}" for v in turns["model_turns_by_oracle_turns"].values())]
        lines.append(f"| {step} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired_successes(records_a: list[dict], records_b: list[dict]) -> dict:
    """Episodes of two evaluations of the same held-out set, by who succeeds: both, only a, only b, neither."""
    success_a = {r["episode_id"]: bool(r["metrics"]["success"]) for r in records_a}
    success_b = {r["episode_id"]: bool(r["metrics"]["success"]) for r in records_b}
    if success_a.keys() != success_b.keys():
        only_one = len(success_a.keys() ^ success_b.keys())
        raise SystemExit(f"the evaluations hold different episodes ({len(success_a)} and {len(success_b)}, "
                         f"{only_one} in one only): pairing needs the same held-out set")
    counts = {"both": 0, "only a": 0, "only b": 0, "neither": 0}
    for episode, a in success_a.items():
        b = success_b[episode]
        counts["both" if a and b else "only a" if a else "only b" if b else "neither"] += 1
    return counts


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar test: the binomial probability, at one half, of a split of the discordant
    episodes at least this uneven."""
    n, k = only_a + only_b, min(only_a, only_b)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0


def compare_curves(dir_a: str, dir_b: str) -> str:
    """A table pairing, step by step, the evaluations of two curves on the same held-out episodes."""
    from streamvln_jax.vlnce.results import read_results

    steps = sorted({r["step"] for r in read_rows(dir_a)} & {r["step"] for r in read_rows(dir_b)})
    if not steps:
        raise SystemExit(f"--compare: {dir_a} and {dir_b} have no measured step in common")
    lines = ["| step | SR a (%) | SR b (%) | both | only a | only b | neither | McNemar exact p |", "|" + "---|" * 8]
    for step in steps:
        a, b = (read_results(os.path.join(d, "eval", f"step_{step}")) for d in (dir_a, dir_b))
        c = paired_successes(a, b)
        n = sum(c.values())
        lines.append(f"| {step} | {100 * (c['both'] + c['only a']) / n:.1f} | {100 * (c['both'] + c['only b']) / n:.1f}"
                     f" | {c['both']} | {c['only a']} | {c['only b']} | {c['neither']} | "
                     f"{mcnemar_exact_p(c['only a'], c['only b']):.3g} |")
    return f"a = {dir_a}, b = {dir_b}\n\n" + "\n".join(lines)


def plot(curves: dict[str, list[dict]], png: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    legend_height = 0.2 * len(curves)  # inches: one legend row (SR, accuracy) per curve, below the axes
    fig, axes = plt.subplots(1, 2, figsize=(11, 4 + legend_height))
    for name, rows in curves.items():
        for ax, x in zip(axes, ("step", "train_seconds")):
            xs = [r[x] / (60 if x == "train_seconds" else 1) for r in rows]
            line, = ax.plot(xs, [100 * r["success"] for r in rows], "o-", label=f"{name}: SR")
            ax.plot(xs, [100 * r["val_first_of_turn_accuracy"] for r in rows], "s--", color=line.get_color(),
                    label=f"{name}: first-of-turn acc. (val)")
    for ax, label in zip(axes, ("training steps (batch 8)", "training wall time (min, this machine)")):
        ax.set_xlabel(label)
        ax.set_ylabel("% on val_unseen")
        ax.grid(alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, (legend_height + 0.1) / (4 + legend_height), 1, 1))
    fig.savefig(png, dpi=110)
    plt.close(fig)


def run_curve(args) -> int:
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    config = recipe_config(args)
    points = sorted(int(s) for s in args.eval_at.split(","))
    if any(s % CHECKPOINT_EVERY or not 0 < s <= args.steps for s in points):
        raise SystemExit(f"--eval-at {args.eval_at}: every step must be a multiple of {CHECKPOINT_EVERY} in "
                         f"1..{args.steps}")
    data = prepare_data(args, config, out)
    rows = read_rows(out)
    done = {r["step"] for r in rows}
    train_seconds = max((r["train_seconds"] for r in rows), default=0.0)
    samples = None
    for step in points:
        if step in done:
            continue
        train_seconds += train_to(config, data, out, step)
        samples = samples or window_sets(config, data)
        row = {"step": step, **measure(config, data, export_step(config, data, out, step),
                                       os.path.join(out, "eval", f"step_{step}"), args.train_windows, samples),
               "train_seconds": round(train_seconds, 1)}
        rows.append(row)
        with open(os.path.join(out, "curve.jsonl"), "a") as f:
            f.write(json.dumps(row) + "\n")
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    tables = format_table(rows) + "\n\n" + format_breakdown(out, [r["step"] for r in rows], data["val_episodes"])
    with open(os.path.join(out, "curve.md"), "w") as f:
        f.write(tables + "\n")
    plot({os.path.basename(out): rows}, os.path.join(out, "curve.png"))
    print(tables)
    return 0


def measure_model(args) -> int:
    """--measure: one model folder on this recipe's held-out episodes, appended to OUT/measured.md."""
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    model_dir = os.path.abspath(args.measure)
    if not os.path.exists(os.path.join(model_dir, "model.yaml")):
        raise SystemExit(f"--measure {args.measure}: not a model folder (no model.yaml)")
    config = recipe_config(args)
    data = prepare_data(args, config, out)
    # named by the whole path: an evaluation resumes in its folder, so two models must never share one
    eval_dir = os.path.join(out, "eval", model_dir.strip(os.sep).replace(os.sep, "__"))
    row = measure(config, data, model_dir, eval_dir, args.train_windows, window_sets(config, data))
    table = os.path.join(out, "measured.md")
    with open(table, "a") as f:
        if f.tell() == 0:
            f.write("| model | episodes | " + METRICS_HEADER + "\n|" + "---|" * 9 + "\n")
        f.write(f"| {model_dir} | {row['episodes']} | " + metric_cells(row) + "\n")
    with open(table) as f:
        print(f.read(), end="")
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.plot:
        plot({os.path.basename(os.path.abspath(d)): read_rows(d) for d in args.plot}, args.png or "curves.png")
        return 0
    if args.compare:
        print(compare_curves(*args.compare))
        return 0
    return measure_model(args) if args.measure else run_curve(args)


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.exit(main())
