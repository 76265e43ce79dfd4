"""The whole job on the embedded simulator, from an empty folder to a trained, evaluated agent.

    streamvln-jax quickstart [--out DIR] [--cotrain]

1. GridWorld-CE scenes and R2R-CE episodes (train and val_unseen on disjoint scenes);
2. oracle trajectories in the StreamVLN trajectory format, and a second set in which random perturbations before
   some turns put the agent off the path or facing a wall and the oracle recovers (collect --noise);
3. the tiny config trained on them on this CPU (checkpoints, progress bar, loss plot);
4. jitted evaluation on val_unseen: random, the untrained model, the trained model and the oracle;
5. a video of one evaluated episode. Every stage resumes from what a previous run left in DIR.

--cotrain also writes GridWorld-QA video QA about the oracle trajectories (eval/gridworld_qa.py) and trains on the
mixture of navigation windows and that QA (docs/training.md, "Co-training").
"""

from __future__ import annotations

import argparse

SIZES = {
    # scenes, episodes per scene, training steps per round and batch, max steps per evaluated episode, DAgger
    # expert share. Round 0 trains on the oracle's trajectories; every later round first collects DAgger
    # trajectories on the train episodes with the previous round's model, then continues training it on all the
    # trajectories so far. noise: the share of turns preceded by an unrecorded random perturbation in a second
    # oracle collection (0: none). start_turn: instructions open with the turn from a start heading turned away from
    # the path onto it (make-episodes --describe-start-turn); turn_amount: that turn says how far
    # (--name-turn-amount). overrides: config overrides of the size's recipe (the
    # command line's come after them). The default has neither DAgger nor noise: docs/quickstart_diagnosis.md
    # measured three DAgger variants, 600 steps with noise 0.3 and 800 oracle steps, and none beat 420 oracle steps
    # within the budget.
    "default": dict(scenes=24, episodes=12, rounds=(420,), batch=8, max_steps=120, beta=0.5, noise=0.0,
                    start_turn=False, turn_amount=False, continue_lr=1.0, overrides=()),
    # The best recipe the learning curves measured (docs/quickstart_diagnosis.md, "Learning curves"): three times
    # the scenes, the start turn named in the instructions with how far it goes, a 3,000-step schedule with the
    # shortest goals first for its first 1,000 steps, from the trainer's random vision tower (SR 42.1 % on its 216
    # held-out episodes; 35.6 % with the turn's side alone).
    "medium": dict(scenes=72, episodes=12, rounds=(3000,), batch=8, max_steps=120, beta=0.5, noise=0.0,
                   start_turn=True, turn_amount=True, continue_lr=1.0, overrides=("data.curriculum_steps=1000",)),
    "small": dict(scenes=2, episodes=6, rounds=(2,), batch=8, max_steps=24, beta=0.5, noise=0.3,
                  start_turn=False, turn_amount=False, continue_lr=1.0, overrides=()),  # the test
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/quickstart", help="output folder (default runs/quickstart)")
    parser.add_argument("--size", choices=sorted(SIZES), default="default",
                        help="default: the README run (~10 min on 2 cores); medium: the best recipe the learning curves "
                             "measured (~45 min on 2 cores, README); small: a smoke run")
    parser.add_argument("--config", default=None, help="model/training config (default: configs/tiny.yaml values)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", default=None,
                        help="training steps per round, comma-separated (default: the size's); every round after "
                             "the first is preceded by a DAgger collection with the previous round's model")
    parser.add_argument("--beta", type=float, default=None, help="DAgger: the expert's share of turns")
    parser.add_argument("--continue-lr", type=float, default=None,
                        help="rounds after the first: peak and minimum learning rates times this, no warm-up "
                             "(default 1: every round starts a fresh warm-up + cosine at the full rates)")
    parser.add_argument("--noise", type=float, default=None,
                        help="a second oracle collection of the train episodes with an unrecorded random "
                             "perturbation before this share of turns (collect --noise); 0: none")
    add_start_turn_arguments(parser)
    parser.add_argument("--cotrain", action="store_true",
                        help="co-train on navigation windows + GridWorld-QA video QA about the train trajectories")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="config overrides, e.g. train.learning_rate=5e-4")


def add_start_turn_arguments(parser: argparse.ArgumentParser, when: str = "") -> None:
    """--[no-]start-turn and --[no-]turn-amount (None: the size's), for the data; `when` prefixes their help."""
    parser.add_argument("--start-turn", action=argparse.BooleanOptionalAction, default=None,
                        help=f"{when}instructions open with the turn from a start heading turned away from the path "
                             "onto it (make-episodes --describe-start-turn; default: the size's, on for medium)")
    parser.add_argument("--turn-amount", action=argparse.BooleanOptionalAction, default=None,
                        help=f"{when}the named start turn says how far: \"turn slightly left\", \"turn around to the "
                             "right\" (make-episodes --name-turn-amount; default: the size's, on for medium)")


def run(args) -> int:
    import functools
    import json
    import logging
    import os
    import time

    from streamvln_jax.vlnce.files import atomic_write

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    began = time.perf_counter()
    size = _size(args)
    config = _config(args, size)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    paths = {k: os.path.join(out, k) for k in ("data", "tokenizer", "trajectories", "untrained", "train", "eval")}
    stage_times = {}

    def stage(name, fn):
        t = time.perf_counter()
        print(f"\n== {name}", flush=True)
        result = fn()
        stage_times[name] = round(time.perf_counter() - t, 1)
        return result

    stage("1/5 scenes and episodes", lambda: _make_data(paths["data"], size, args.seed))
    tokenizer = stage("tokenizer", lambda: _tokenizer(paths["tokenizer"], config))
    train_eps, val_eps = _episodes(paths["data"])
    scenes_dir = os.path.join(paths["data"], "scenes")
    stage("2/5 oracle trajectories", lambda: _collect(train_eps, scenes_dir, paths["trajectories"], config))
    qa_dir = os.path.join(out, "gridworld_qa") if getattr(args, "cotrain", False) else None
    if qa_dir:
        stage("2/5 GridWorld-QA clips", lambda: _make_qa(paths["trajectories"], scenes_dir, qa_dir, config))
    folders, previous = [paths["trajectories"]], None
    if size["noise"] > 0:
        folders.append(os.path.join(out, "noisy"))
        stage("2/5 noise-injected oracle trajectories", functools.partial(
            _collect, train_eps, scenes_dir, folders[-1], config, noise=size["noise"], seed=args.seed))
    stage("untrained checkpoint", lambda: _untrained(paths["untrained"], config, tokenizer))
    for r, steps in enumerate(size["rounds"]):
        model_dir = paths["train"] if r == len(size["rounds"]) - 1 else os.path.join(out, f"train_round{r}")
        if r > 0:
            folders.append(os.path.join(out, f"dagger{r}"))
            stage(f"3/5 DAgger trajectories, round {r}", functools.partial(
                _collect, train_eps, scenes_dir, folders[-1], config, policy=previous, beta=size["beta"], seed=r))
        round_config = _round_config(config, steps, previous, size["continue_lr"] if r else 1.0)
        stage(f"3/5 training, round {r}", functools.partial(_train, round_config, list(folders), model_dir, tokenizer,
                                                            qa_dir))
        previous = model_dir
    rows = stage("4/5 evaluation on val_unseen", lambda: _evaluate(
        config, val_eps, scenes_dir, paths, {"random": "random", "untrained model": paths["untrained"],
                                             "trained model": paths["train"], "oracle": "oracle"}))
    table = format_table(rows)
    print("\n" + table)
    video = _first_video(os.path.join(paths["eval"], "trained_model"))
    loss_png = os.path.join(paths["train"], "loss.png")
    elapsed = time.perf_counter() - began
    peak_rss, children_peak_rss = _peak_rss_mib()
    report = {"rows": rows, "stage_seconds": stage_times, "cotrain": bool(qa_dir), "rounds": list(size["rounds"]),
              "beta": size["beta"],
              "noise": size["noise"], "continue_lr": size["continue_lr"],
              "seconds": round(elapsed, 1), "peak_rss_mib": peak_rss,
              "children_peak_rss_mib": children_peak_rss,
              "video": video, "loss_plot": loss_png, "size": args.size, "train_episodes": len(train_eps),
              "val_episodes": len(val_eps)}
    with atomic_write(os.path.join(out, "quickstart.json")) as f:
        json.dump(report, f, indent=1)
    with atomic_write(os.path.join(out, "results.md")) as f:
        f.write(table + "\n")
    print(f"\nvideo of an evaluated episode: {video}\ntraining loss plot: {loss_png}\n"
          f"table: {os.path.join(out, 'results.md')}\n"
          f"took {elapsed / 60:.1f} min, peak memory {peak_rss:.0f} MiB (its largest child process "
          f"{children_peak_rss:.0f} MiB)")
    return 0


# ---------------------------------------------------------------------------------------------- stages


def _size(args) -> dict:
    from streamvln_jax.errors import UserError

    size = dict(SIZES[args.size])
    if getattr(args, "rounds", None):
        try:
            size["rounds"] = tuple(int(v) for v in args.rounds.split(","))
        except ValueError:
            raise UserError(f"--rounds {args.rounds!r}: expected comma-separated step counts, e.g. 300,150") from None
        if not all(v > 0 for v in size["rounds"]):
            raise UserError(f"--rounds {args.rounds!r}: every round needs at least one step")
    for key in ("beta", "noise", "continue_lr", "start_turn", "turn_amount"):
        if getattr(args, key, None) is not None:
            size[key] = getattr(args, key)
    if not size["start_turn"]:
        if getattr(args, "turn_amount", None):
            raise UserError("--turn-amount names the amount of the named start turn: add --start-turn")
        size["turn_amount"] = False  # no start turn named, no amount to name
    return size


def _config(args, size):
    from streamvln_jax.config import load_config

    path = args.config or _default_config_path()
    # STOP weighted 5x in the loss: with the official objective the model almost never predicts STOP where the
    # oracle stops (docs/quickstart_diagnosis.md: SR 6.9 -> 19.4 on the same data and steps).
    overrides = [f"train.batch_size={size['batch']}", f"sim.max_steps={size['max_steps']}",
                 f"train.seed={args.seed}", "train.checkpoint_every=200", "train.stop_loss_weight=5",
                 *size["overrides"], *args.overrides]
    return load_config(path, overrides)


def _round_config(config, steps: int, init: str | None, lr_scale: float = 1.0):
    """A training round: its step count, and the previous round's model as the starting point (fresh AdamW
    state and a fresh cosine schedule). lr_scale != 1: the rates are scaled and the warm-up dropped, so a later
    round continues from the previous model instead of restarting at the full peak rate."""
    import dataclasses

    train = dataclasses.replace(config.train, steps=steps, init_checkpoint=init or config.train.init_checkpoint)
    if lr_scale != 1.0:
        t = config.train
        train = dataclasses.replace(train, warmup_ratio=0.0, learning_rate=t.learning_rate * lr_scale,
                                    vision_learning_rate=t.vision_learning_rate * lr_scale,
                                    projector_learning_rate=t.projector_learning_rate * lr_scale,
                                    min_learning_rate=t.min_learning_rate * lr_scale)
    return dataclasses.replace(config, train=train)


def _default_config_path() -> str:
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    for candidate in (os.path.join(here, "configs", "tiny.yaml"), os.path.join(here, "..", "configs", "tiny.yaml")):
        if os.path.exists(candidate):
            return candidate
    raise FileNotFoundError("configs/tiny.yaml not found next to the package; pass --config")


def _make_data(out: str, size: dict, seed: int) -> None:
    import json
    import os

    from streamvln_jax.errors import UserError
    from streamvln_jax.sim.episodes_gen import make_dataset
    from streamvln_jax.vlnce.files import atomic_write

    # Short goals (3-8 m, about 15-35 oracle steps): a task a tiny model can learn in minutes on a CPU.
    recipe = dict(scenes=size["scenes"], episodes_per_scene=size["episodes"], seed=seed, val_fraction=0.25,
                  geodesic_range=[3.0, 8.0], describe_start_turn=size["start_turn"],
                  name_turn_amount=size["turn_amount"])
    recipe_path = os.path.join(out, "recipe.json")
    if os.path.exists(os.path.join(out, "episodes", "val_unseen", "val_unseen.json.gz")):
        if os.path.exists(recipe_path):
            with open(recipe_path) as f:
                made = json.load(f)
            differ = sorted(k for k in recipe if made.get(k) != recipe[k])
            if differ:
                raise UserError(f"{recipe_path}: this folder's data were made with "
                                + ", ".join(f"{k}={made.get(k)!r}" for k in differ) + "; this run asks for "
                                + ", ".join(f"{k}={recipe[k]!r}" for k in differ)
                                + ". Pass another --out, or the options that made it")
        print(f"reusing {out}")
        return
    summary = make_dataset(out, size["scenes"], size["episodes"], seed=seed, val_fraction=recipe["val_fraction"],
                           geodesic_range=tuple(recipe["geodesic_range"]),
                           describe_start_turn=recipe["describe_start_turn"],
                           name_turn_amount=recipe["name_turn_amount"])
    with atomic_write(recipe_path) as f:
        json.dump(recipe, f, indent=1)
    print(f"{summary['train']} train and {summary['val_unseen']} val_unseen episodes on {summary['scenes']} scenes "
          f"(oracle success {summary['oracle_success']:.2f})")


def _tokenizer(out: str, config):
    import os

    from streamvln_jax.sim.episodes_gen import instruction_corpus
    from streamvln_jax.text.tokenizer import build_tiny_tokenizer, load_tokenizer

    if os.path.exists(os.path.join(out, "tokenizer.json")):
        return load_tokenizer(out)
    return build_tiny_tokenizer(instruction_corpus(), vocab_size=config.model.llm.vocab_size, out_dir=out)


def _episodes(data_dir: str):
    import os

    from streamvln_jax.vlnce.episodes import load_episodes

    def split(name):
        return load_episodes(os.path.join(data_dir, "episodes", name, f"{name}.json.gz"))

    return split("train"), split("val_unseen")


def _collect(episodes, scenes_dir: str, out: str, config, policy: str = "oracle", beta: float = 1.0,
             seed: int = 0, noise: float = 0.0) -> None:
    import dataclasses
    import os

    from streamvln_jax.collection.collect import collect
    from streamvln_jax.vlnce.provenance import PROVENANCE

    # The evaluation's shorter step limit must not cut the oracle's demonstrations
    # (docs/streamvln_facts.md, "Trajectory data": 498).
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, max_steps=500))
    # Through collect whenever the folder names its producer: collect resumes from the folder's log, so a killed
    # collection is finished here instead of being taken for a whole one (annotations.json is written as
    # trajectories finish). An index without provenance.json cannot be checked against this run and is used as is.
    if os.path.exists(os.path.join(out, "annotations.json")) and not os.path.exists(os.path.join(out, PROVENANCE)):
        print(f"reusing {out}")
        return
    stats = collect(episodes, scenes_dir, out, config, policy=policy, beta=beta, seed=seed, noise=noise)
    if stats.already_done == len(episodes):
        print(f"reusing {out}")
        return
    print(f"wrote {stats.written} trajectories to {out} (skipped {stats.skipped_long}; turns driven by the expert "
          f"{stats.expert_turns}, by the policy {stats.policy_turns}; {stats.perturbations} random perturbations)")


QA_FRAMES = 8  # frames per GridWorld-QA sample: 8 x 16 tokens at the tiny config's 112 px


def _make_qa(trajectories: str, scenes_dir: str, out: str, config) -> None:
    import os

    from streamvln_jax.eval.gridworld_qa import ANNOTATIONS, write_gridworld_qa

    if os.path.exists(os.path.join(out, ANNOTATIONS)):
        print(f"reusing {out}")
        return
    count = write_gridworld_qa(trajectories, scenes_dir, out, hfov_deg=config.sim.hfov)
    print(f"wrote {count} GridWorld-QA clips to {out}")


def cotrain_config(config, folders: list, qa_dir: str):
    """`config` with a proportional mixture: the navigation windows of `folders` and the GridWorld-QA of qa_dir."""
    import dataclasses
    import os

    from streamvln_jax.config import AnnotationConfig, MixtureConfig, SourceConfig
    from streamvln_jax.eval.gridworld_qa import ANNOTATIONS

    nav = SourceConfig(name="nav", kind="trajectories", annotations=tuple(AnnotationConfig(path=f) for f in folders))
    qa = SourceConfig(name="gridworld_qa", kind="llava_video", media=qa_dir, num_frames=QA_FRAMES,
                      annotations=(AnnotationConfig(path=os.path.join(qa_dir, ANNOTATIONS)),))
    return dataclasses.replace(config, mixture=MixtureConfig(sources=(nav, qa)),
                               data=dataclasses.replace(config.data, folders=()))


def _untrained(out: str, config, tokenizer) -> None:
    import os

    from streamvln_jax.model import save_pretrained
    from streamvln_jax.model.params import host_init_params

    if os.path.exists(os.path.join(out, "model.yaml")):
        return
    # The trainer's own initialisation (train.seed), so "untrained" is the run's step 0.
    save_pretrained(out, config.model, host_init_params(config.model, config.train.seed, config.model.param_dtype))
    tokenizer.save_pretrained(out)


def train_pipeline(config, folders: list, tokenizer, qa_dir: str | None = None):
    """(the trainer's config, its input pipeline): the navigation windows of `folders`, in the proportional mixture
    with the GridWorld-QA of qa_dir when it is given."""
    import dataclasses

    from streamvln_jax.data.pipeline import make_train_pipeline
    from streamvln_jax.train.trainer import local_batch_size

    if qa_dir:
        config = cotrain_config(config, folders, qa_dir)
    elif not config.mixture.sources:  # a config with its own mixture names its folders there
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, folders=tuple(folders)))
    return config, make_train_pipeline(config, tokenizer, list(config.data.folders),
                                       batch_size=local_batch_size(config), seed=config.data.seed)


def _train(config, folders: list, out: str, tokenizer, qa_dir: str | None) -> None:
    import os

    from streamvln_jax.train.trainer import RunOptions, run_training

    if os.path.exists(os.path.join(out, "model.yaml")):
        print(f"reusing {out}")
        return
    config, pipeline = train_pipeline(config, folders, tokenizer, qa_dir)
    sizes = ", ".join(f"{n} {k}" for n, k in zip(pipeline.source_sizes, pipeline.source_names))
    print(f"{pipeline.num_windows} training samples ({sizes}), {config.train.steps} steps of {config.train.batch_size}")
    result = run_training(config, lambda: iter(pipeline.dataset), out, RunOptions(total_steps=config.train.steps),
                          tokenizer)
    print(f"final loss {result.losses.get(result.last_step, float('nan')):.4f}")


def _evaluate(config, episodes, scenes_dir: str, paths: dict, policies: dict) -> list:
    import os

    from streamvln_jax.eval.runner import EvalOptions, build_policy, run_eval

    rows = []
    for label, spec in policies.items():
        out = os.path.join(paths["eval"], label.replace(" ", "_"))
        os.makedirs(out, exist_ok=True)
        bundle = build_policy(spec, config, batch_size=8)
        videos = 1 if label == "trained model" else 0
        summary = run_eval(bundle, episodes, scenes_dir, EvalOptions(out_dir=out, batch_size=8, videos=videos))
        rows.append({"policy": label, **{k: summary.get(k) for k in
                                         ("distance_to_goal", "success", "oracle_success", "spl", "ndtw",
                                          "episodes")}})
    return rows


def format_table(rows: list) -> str:
    header = "| policy | NE (m) | SR (%) | OS (%) | SPL (%) | nDTW (%) | episodes |"
    lines = [header, "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['distance_to_goal']:.2f} | {100 * r['success']:.1f} | "
                     f"{100 * r['oracle_success']:.1f} | {100 * r['spl']:.1f} | {100 * r['ndtw']:.1f} | "
                     f"{r['episodes']} |")
    return "\n".join(lines)


def _first_video(eval_dir: str) -> str | None:
    import glob
    import os

    found = sorted(glob.glob(os.path.join(eval_dir, "videos", "*")))
    return found[0] if found else None


def _peak_rss_mib() -> tuple[float, float]:
    """(this process's peak resident memory, the largest finished child process's), in MiB."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return own / 1024.0, children / 1024.0
