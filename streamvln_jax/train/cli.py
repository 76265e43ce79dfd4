"""Train or fine-tune StreamVLN from a YAML config with key=value overrides.

    streamvln-jax train --config configs/tiny.yaml --data data/R2R,data/RxR --tokenizer ckpt/ train.steps=200

Data folders come from --data or data.folders; the tokenizer from --tokenizer or the train.init_checkpoint folder.
A run resumes from the latest complete checkpoint in train.out_dir; a config that differs from the checkpoint's
in a key that changes the run is refused unless --allow-change names it. Multi-host: see docs/training.md.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML config (default: the built-in defaults)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. train.steps=100")
    parser.add_argument("--data", help="comma-separated trajectory folders (overrides data.folders)")
    parser.add_argument("--tokenizer", help="tokenizer folder (default: train.init_checkpoint)")
    parser.add_argument("--out", help="output folder (overrides train.out_dir)")
    parser.add_argument("--synthetic", action="store_true",
                        help="train on synthetic windows instead of data (smoke tests; needs train.steps)")
    parser.add_argument("--stop-after", type=int, help="stop after this step (the schedule still spans train.steps)")
    parser.add_argument("--allow-change", action="append", default=[], metavar="KEY[,KEY...]",
                        help="resume although these config keys differ from the checkpoint's (a deliberate change, "
                             "e.g. train.steps to extend a run; logged in metrics.jsonl); other changes are refused")
    parser.add_argument("--peak-tflops", type=float, help="peak TFLOP/s of one device for the MFU estimate")
    parser.add_argument("--coordinator", help="multi-host: coordinator host:port (not needed on SLURM / TPU pods)")
    parser.add_argument("--num-processes", type=int, help="multi-host: number of processes")
    parser.add_argument("--process-id", type=int, help="multi-host: this process's index")
    parser.add_argument("--multi-host", action="store_true",
                        help="multi-host: always call jax.distributed.initialize() and let JAX detect the cluster "
                             "(TPU VM pod slices, where nothing in the environment says so; launch/tpu_pod.sh)")
    parser.add_argument("--record-batches", action="store_true",
                        help="store a hash of every batch in metrics.jsonl, and each process's loss, batch hash and "
                             "sample ids in batches/process-<i>.jsonl (to check what a resume or each process saw)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (log files only)")
    parser.add_argument("--plan", metavar="PROCESSES,DEVICES",
                        help="print the resolved config, data, tokenizer and output paths, the mesh and the batch "
                             "split for PROCESSES processes of DEVICES devices each (0: unknown), check that the "
                             "inputs exist, and exit without starting JAX (the launch scripts run this first)")


def _tokenizer(args, config):
    from streamvln_jax.errors import UserError
    from streamvln_jax.text.tokenizer import load_tokenizer

    path = args.tokenizer or config.train.init_checkpoint
    if not path:
        raise UserError("no tokenizer: pass --tokenizer DIR or set train.init_checkpoint to a converted checkpoint")
    return load_tokenizer(path)


def _data_source(args, config):
    """(make_iterator, batches per epoch or None, tokenizer or None, pipeline or None)."""
    from streamvln_jax.errors import UserError
    from streamvln_jax.train.trainer import local_batch_size

    local = local_batch_size(config)
    if args.synthetic:
        import jax

        from streamvln_jax.train.synthetic import SyntheticWindows

        def make():
            return SyntheticWindows(config, config.train.batch_size, seed=config.data.seed,
                                    shard_index=jax.process_index(), shard_count=jax.process_count())

        return make, None, None, None
    folders = [f for f in config.data.folders if f]
    if not folders and not config.mixture.sources:
        raise UserError("no training data: pass --data DIR[,DIR...], set data.folders or mixture.sources (or use "
                        "--synthetic)")
    from streamvln_jax.data.pipeline import make_train_pipeline

    tokenizer = _tokenizer(args, config)
    pipeline = make_train_pipeline(config, tokenizer, folders, batch_size=local, seed=config.data.seed)

    def make():
        import jax

        from streamvln_jax.train.batches import AgreedShapes

        it = iter(pipeline.dataset)
        # Each process picks its batch's length bucket; several processes must agree on one per step.
        return AgreedShapes(it, pipeline.pad_id) if jax.process_count() > 1 else it

    return make, pipeline.batches_per_epoch, tokenizer, pipeline


def _load_config(args):
    """The config with --out as train.out_dir and --data as data.folders (so that a resume compares them)."""
    import dataclasses

    from streamvln_jax.config import load_config

    overrides = list(args.overrides)
    if args.out:
        overrides.append(f"train.out_dir={args.out}")
    config = load_config(args.config, overrides)
    if args.data:
        folders = tuple(f for f in args.data.split(",") if f)
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, folders=folders))
    return config


def plan(args: argparse.Namespace) -> list[str]:
    """`key=value` lines of what a launch would run (paths absolute), or a UserError naming what is wrong."""
    import os

    from streamvln_jax.errors import UserError
    from streamvln_jax.sharding import mesh_shape

    try:
        processes, devices = (int(v) for v in args.plan.split(","))
    except ValueError:
        raise UserError(f"--plan {args.plan!r}: expected PROCESSES,DEVICES (two integers)") from None
    config = _load_config(args)
    lines = [f"config={os.path.abspath(args.config) if args.config else '(defaults)'}"]
    if args.synthetic:
        lines.append("data=(synthetic)")
    else:
        folders = [f for f in config.data.folders if f]
        if not folders and not config.mixture.sources:
            raise UserError("no training data: pass --data DIR[,DIR...], set data.folders or mixture.sources")
        for source in config.mixture.sources:
            for annotation in source.annotations:
                if not os.path.exists(annotation.path):
                    raise UserError(f"mixture source {source.name!r}: {os.path.abspath(annotation.path)} does not "
                                    "exist (missing, or not mounted here)")
                lines.append(f"data={source.name}:{source.kind}:{os.path.abspath(annotation.path)}")
        for folder in folders:
            if not os.path.isfile(os.path.join(folder, "annotations.json")):
                raise UserError(f"data folder {os.path.abspath(folder)}: no annotations.json (missing, or not "
                                "mounted here)")
            lines.append(f"data={os.path.abspath(folder)}")
        tokenizer = args.tokenizer or config.train.init_checkpoint
        if not tokenizer:
            raise UserError("no tokenizer: pass --tokenizer DIR or set train.init_checkpoint")
        if not os.path.isdir(tokenizer):
            raise UserError(f"tokenizer folder {os.path.abspath(tokenizer)} does not exist")
        lines.append(f"tokenizer={os.path.abspath(tokenizer)}")
    if config.train.init_checkpoint and not os.path.isdir(config.train.init_checkpoint):
        raise UserError(f"train.init_checkpoint={config.train.init_checkpoint} does not exist")
    lines.append(f"out_dir={os.path.abspath(config.train.out_dir)}")
    batch = config.train.batch_size
    if processes > 0:
        if batch % processes:
            raise UserError(f"train.batch_size={batch} must divide by the {processes} processes")
        lines.append(f"processes={processes} (train.batch_size={batch}: {batch // processes} per process)")
    if processes > 0 and devices > 0:
        shape = mesh_shape(config.mesh, processes * devices)
        lines.append(f"devices={processes * devices} ({devices} per process)")
        lines.append("mesh=" + " x ".join(f"{n}={v}" for n, v in zip(("data", "fsdp", "tensor"), shape)))
        split = shape[0] * shape[1] * config.train.grad_accum
        if batch % split:
            raise UserError(f"train.batch_size={batch} must divide by grad_accum x data x fsdp = {split}")
    else:
        lines.append(f"mesh=data={config.mesh.data} x fsdp={config.mesh.fsdp} x tensor={config.mesh.tensor} "
                     "(-1: the remaining devices)")
    return lines


def run(args: argparse.Namespace) -> int:
    if args.plan:
        print("\n".join(plan(args)))
        return 0
    from streamvln_jax import sharding

    # before any device use
    sharding.initialize_distributed(args.coordinator, args.num_processes, args.process_id, args.multi_host)

    import logging

    import jax

    from streamvln_jax.train.trainer import RunOptions, run_training, schedule_steps

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("streamvln_jax").setLevel(logging.INFO)  # ours at INFO; orbax/absl stay quiet
    config = _load_config(args)
    make_iterator, per_epoch, tokenizer, pipeline = _data_source(args, config)
    options = RunOptions(total_steps=schedule_steps(config, per_epoch), stop_after=args.stop_after,
                         peak_flops=args.peak_tflops * 1e12 if args.peak_tflops else None,
                         progress=not args.no_progress, record_batches=args.record_batches,
                         allow_changes=tuple(k for item in args.allow_change for k in item.split(",") if k),
                         skipped_by_source=pipeline and (lambda: {n: pipeline.windows_skipped.by_source[n]
                                                                  for n in pipeline.source_names}))
    result = run_training(config, make_iterator, config.train.out_dir, options, tokenizer)
    if jax.process_index() == 0:
        last = result.losses.get(result.last_step)
        resumed = f", resumed from step {result.resumed_from}" if result.resumed_from is not None else ""
        loss = f", loss {last:.4f}" if last is not None else ""
        print(f"trained to step {result.last_step} of {options.total_steps}{resumed}{loss}; outputs in {result.out_dir}")
        if pipeline is not None:
            skipped = {f"{name}: {k}": v for name, c in pipeline.read_skipped.items() for k, v in c.items()}
            skipped |= {f"sample: {k}": v for k, v in pipeline.windows_skipped.counts.items()}
            if skipped:
                print(f"skipped: {skipped}")
    return 0
