"""The training loop: mesh, state (fresh, from a converted checkpoint, or resumed), the jitted step, async
checkpoints, metrics, and the final model folder (loadable by `streamvln_jax.model.load_pretrained`).

    out_dir/checkpoints/<step>/   orbax: state (params, optimizer state, step), data-iterator state, config
    out_dir/metrics.jsonl         one record per step (loss, lr, grad_norm, tokens_per_s, step_time, mfu, ...)
    out_dir/tb/                   TensorBoard events
    out_dir/loss.png              the loss and LR curves
    out_dir/model.yaml, params/   the final model (+ tokenizer files when a tokenizer is given)
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

from streamvln_jax.config import Config, save_config, to_dict
from streamvln_jax.errors import UserError
from streamvln_jax.train import checkpoints as ckpt_lib
from streamvln_jax.train import monitor
from streamvln_jax.train import optimizer as opt_lib
from streamvln_jax import sharding as shd
from streamvln_jax.train import step as step_lib
from streamvln_jax.train.batches import AgreedShapes

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Knobs of one invocation that are not part of the experiment config."""

    total_steps: int  # the schedule's length (train.steps, or one epoch)
    stop_after: int | None = None  # stop at this step (as if killed after it); None: run to total_steps
    async_checkpoints: bool = True
    record_batches: bool = False  # store a fingerprint of every host batch in metrics.jsonl (tests)
    peak_flops: float | None = None  # per device; None: looked up from the device kind
    progress: bool = True
    save_final: bool = True
    num_devices: int | None = None  # use only the first n devices (tests); None: all
    allow_changes: tuple[str, ...] = ()  # config keys a resume may change on purpose (logged in metrics.jsonl)
    skipped_by_source: Callable[[], dict] | None = None  # samples skipped so far, by source (the data pipeline)


@dataclasses.dataclass
class RunResult:
    last_step: int
    resumed_from: int | None
    losses: dict[int, float]
    out_dir: Path


def _restore_or_init(config: Config, mesh, optimizer, shardings, checkpoints, iterator):
    """(state, resumed step or None): the latest complete checkpoint, else init_checkpoint, else random."""
    latest = checkpoints.latest_step()
    if latest is not None:
        abstract = step_lib.abstract_state(config, optimizer, shardings)
        state, _ = checkpoints.restore(latest, abstract, iterator)
        log.info("resumed from %s/%d", checkpoints.directory, latest)
        return state, latest
    if config.train.init_checkpoint:
        from streamvln_jax.model import load_model_config, load_pretrained

        _check_same_shapes(load_model_config(config.train.init_checkpoint), config)  # before reading 15 GB
        _, params = load_pretrained(config.train.init_checkpoint, config.train.master_dtype, shardings.params)
        return step_lib.init_state(config, mesh, optimizer, params, shardings), None
    return step_lib.init_state(config, mesh, optimizer, None, shardings), None


# Config keys a resume may change freely: they decide what is logged, kept or shown, or how a value is computed
# (model.remat recomputes the same activations), never the updates. agent.* and sim.* are not read by training.
RESUME_NEUTRAL = ("train.log_every", "train.checkpoint_every", "train.keep_checkpoints", "train.out_dir",
                  "train.init_checkpoint", "data.num_workers", "model.remat", "mesh.", "agent.", "sim.")


def flat_config(tree: dict, prefix: str = "") -> dict:
    """{"train.steps": 100, ...}: every leaf of a config dict under its dotted key (lists as tuples)."""
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(flat_config(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = tuple(value) if isinstance(value, list) else value
    return flat


def resume_changes(saved: dict, config: Config) -> dict:
    """{key: (saved value, new value)} of the run-changing keys (all but RESUME_NEUTRAL) that differ. A key the
    saved config lacks (a section added since it was written) counts as its default, which that run trained with."""
    old = flat_config(to_dict(Config())) | flat_config(saved)
    new = flat_config(to_dict(config))
    keys = [k for k in dict.fromkeys([*old, *new]) if not k.startswith(RESUME_NEUTRAL)]
    return {k: (old.get(k), new.get(k)) for k in keys if old.get(k) != new.get(k)}


def check_resume(saved: dict, config: Config, allowed: tuple[str, ...], where) -> dict:
    """The changes `allowed` lets through; a UserError listing each change it does not."""
    changes = resume_changes(saved, config)
    refused = {k: v for k, v in changes.items() if k not in allowed}
    if refused:
        listed = "; ".join(f"{k}: {a!r} in the checkpoint, {b!r} now" for k, (a, b) in refused.items())
        raise UserError(f"{where}: resuming with a changed config ({listed}). Resume with the saved values, train "
                        f"into another train.out_dir, or pass --allow-change {','.join(refused)} if the change is "
                        "deliberate (it is logged in metrics.jsonl)")
    return changes


def _check_same_shapes(model_cfg, config: Config) -> None:
    ours = dataclasses.replace(config.model, dtype=model_cfg.dtype, param_dtype=model_cfg.param_dtype,
                               remat=model_cfg.remat)
    if ours != model_cfg:
        raise UserError(f"train.init_checkpoint={config.train.init_checkpoint}: its model.yaml differs from the "
                        "config's model section (shapes); use the checkpoint's model section")


def _step_metrics(config: Config, device_metrics: dict, host_batch: dict, seconds: float, devices: int,
                  peak: float | None, vision_trains: bool) -> dict:
    m = jax.device_get(device_metrics)
    names = monitor.source_names(config)
    sums = {k: m.pop(k) for k in monitor.SOURCE_SUMS} if names else {}
    m = {k: float(v) for k, v in m.items()} | monitor.per_source(names, sums)
    flops = monitor.batch_flops(config, host_batch, vision_trains) * jax.process_count()
    m["step_time"] = seconds
    m["tokens_per_s"] = m["tokens"] / seconds if seconds > 0 else float("nan")
    m["tflops_per_device"] = flops / seconds / devices / 1e12 if seconds > 0 else float("nan")
    m["mfu"] = flops / seconds / (devices * peak) if peak and seconds > 0 else float("nan")
    return m


def weighted_tokens(config: Config, tokenizer: Any) -> tuple:
    """The (token id, loss weight) pairs of the train step: the STOP action token's under train.stop_loss_weight."""
    weight = config.train.stop_loss_weight
    if weight == 1.0:
        return ()
    if not weight > 0:
        raise UserError(f"train.stop_loss_weight must be > 0, got {weight}")
    if tokenizer is None:
        raise UserError("train.stop_loss_weight needs the tokenizer (its STOP token id); this run was given none")
    from streamvln_jax.text.tokenizer import action_token_ids

    return ((action_token_ids(tokenizer)[0], float(weight)),)


def run_training(config: Config, make_iterator: Callable[[], Iterator[dict]], out_dir: str | Path,
                 options: RunOptions, tokenizer: Any = None) -> RunResult:
    """Train from `make_iterator()` (this process's numpy batches) under config.mesh; resumes from out_dir."""
    out_dir = Path(out_dir)
    primary = ckpt_lib.is_primary()
    checkpoints = ckpt_lib.TrainCheckpoints(out_dir / "checkpoints", config.train.checkpoint_every,
                                            config.train.keep_checkpoints, options.async_checkpoints)
    latest = checkpoints.latest_step()
    try:  # before anything is built for the resumed run
        changes = {} if latest is None else check_resume(checkpoints.saved_config(latest), config,
                                                         options.allow_changes, checkpoints.directory / str(latest))
    except UserError:
        checkpoints.close()
        raise
    devices = jax.devices()[:options.num_devices] if options.num_devices else None
    mesh = shd.make_mesh(config.mesh, devices)
    optimizer = opt_lib.make_optimizer(config.train, options.total_steps, config.model)
    shardings = step_lib.state_shardings(config, mesh, optimizer)
    sources = monitor.source_names(config)
    step_fn = step_lib.make_train_step(config, mesh, optimizer, options.total_steps, shardings,
                                       weighted_tokens=weighted_tokens(config, tokenizer),
                                       num_sources=max(1, len(sources)))
    if primary:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, out_dir / "config.yaml")
    iterator = make_iterator()
    if not (hasattr(iterator, "get_state") and hasattr(iterator, "set_state")):
        raise UserError("the data iterator must be checkpointable (get_state / set_state), like grain's")
    if jax.process_count() > 1 and not isinstance(iterator, AgreedShapes):
        iterator = AgreedShapes(iterator, pad_id=None)  # fixed-shape sources: checks that the shapes agree
    state, resumed = _restore_or_init(config, mesh, optimizer, shardings, checkpoints, iterator)
    start = int(jax.device_get(state.step))
    stop = min(options.total_steps, options.stop_after or options.total_steps)
    log.info("%s; mesh %s; steps %d..%d of %d", shd.describe_process(), shd.describe(mesh), start, stop,
             options.total_steps)
    peak = options.peak_flops or monitor.peak_flops(jax.devices()[0].device_kind)
    vision_trains = "vision" in opt_lib.trainable_parts(config.train)
    logger = monitor.MetricsLogger(out_dir, options.total_steps, start, primary, options.progress)
    if changes:
        log.warning("resuming from step %d with deliberate changes: %s", start, changes)
        logger.event(start, "resume_changes", {k: list(v) for k, v in changes.items()})
    losses: dict[int, float] = {}
    pending = None  # (step, device metrics, host batch, dispatch time): fetched after the next dispatch
    finished = 0.0  # when the previous step's metrics were ready
    try:
        for step in range(start, stop):
            host_batch = next(iterator)
            batch = shd.global_batch(mesh, step_lib.select_batch(host_batch, max(1, len(sources))))
            began = time.perf_counter()
            state, device_metrics = step_fn(state, batch)
            if pending is not None:
                finished = _finish_step(config, logger, pending, finished, losses, mesh, peak, vision_trains, options)
            pending = (step + 1, device_metrics, host_batch, began)
            if checkpoints.should_save(step + 1, options.total_steps):
                checkpoints.save(step + 1, state, iterator, config)
        if pending is not None:
            _finish_step(config, logger, pending, finished, losses, mesh, peak, vision_trains, options)
        checkpoints.wait()
        if options.save_final and stop == options.total_steps:
            write_final_model(out_dir, config, state.params, tokenizer)
    finally:
        checkpoints.close()
        logger.close()
    return RunResult(stop, resumed, losses, out_dir)


def _finish_step(config, logger, pending, previous_finished: float, losses: dict[int, float], mesh, peak,
                 vision_trains, options) -> float:
    """Logs the pending step's metrics into metrics.jsonl and `losses`; returns when they were ready.

    A step is timed from its dispatch or the previous step's end, whichever is later: the next step is dispatched
    before this one's metrics are awaited, so timing from the dispatch alone would count the steps' overlap twice.
    """
    step, device_metrics, host_batch, began = pending
    jax.block_until_ready(device_metrics)
    finished, now = time.perf_counter(), time.time()
    metrics = _step_metrics(config, device_metrics, host_batch, finished - max(began, previous_finished),
                            mesh.devices.size, peak, vision_trains)
    metrics["time"] = now  # seconds since the epoch at the step's end
    if options.skipped_by_source is not None:
        metrics |= {f"skipped/{name}": float(n) for name, n in options.skipped_by_source().items()}
    show = step % max(1, config.train.log_every) == 0
    if options.record_batches:
        from streamvln_jax.train.synthetic import fingerprint

        metrics["batch"] = fingerprint(step_lib.select_batch(host_batch))
        _record_process_batch(logger.out_dir, step, metrics, host_batch)
    logger.log(step, metrics, show=show)
    if show and not options.progress and ckpt_lib.is_primary():  # no bar: a log line instead
        log.info("step %d: loss %.4f, lr %.3g, grad_norm %.3g, %.0f tokens/s, %.2f s/step", step, metrics["loss"],
                 metrics.get("lr", float("nan")), metrics.get("grad_norm", float("nan")), metrics["tokens_per_s"],
                 metrics["step_time"])
    losses[step] = metrics["loss"]
    return finished


def _record_process_batch(out_dir: Path, step: int, metrics: dict, host_batch: dict) -> None:
    """out_dir/batches/process-<i>.jsonl: what this process saw and computed at each step (tests, debugging)."""
    import json

    record = {"step": step, "loss": metrics["loss"], "batch": metrics["batch"],
              "shapes": {k: list(np.shape(v)) for k, v in host_batch.items()}}
    if "sample_ids" in host_batch:  # with the source index first when the pipeline gives one
        sources = host_batch.get("source", [])
        record["sample_ids"] = [[int(k) for k in (*sources[r:r + 1], *row)]
                                for r, row in enumerate(host_batch["sample_ids"])]
    path = out_dir / "batches" / f"process-{jax.process_index()}.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def write_final_model(out_dir: Path, config: Config, params: dict, tokenizer: Any = None) -> None:
    """model.yaml + params/ (in model.param_dtype) + tokenizer files: what eval and serve load."""
    from streamvln_jax.model import save_pretrained
    from streamvln_jax.train.step import cast_tree

    params_dir = out_dir / "params"
    if ckpt_lib.is_primary() and params_dir.exists():
        shutil.rmtree(params_dir)  # a re-run of a finished job rewrites the final model
    save_pretrained(out_dir, config.model, cast_tree(params, config.model.param_dtype))
    if tokenizer is not None and ckpt_lib.is_primary():
        tokenizer.save_pretrained(str(out_dir))


def schedule_steps(config: Config, batches_per_epoch: int | None) -> int:
    """train.steps, or one epoch of this process's batches when it is 0
    (docs/streamvln_facts.md, "Training hyper-parameters": one epoch)."""
    if config.train.steps > 0:
        return config.train.steps
    if not batches_per_epoch:
        raise UserError("train.steps=0 means one epoch, but the data source does not know its length")
    return int(batches_per_epoch)


def local_batch_size(config: Config) -> int:
    if config.train.batch_size % jax.process_count():
        raise UserError(f"train.batch_size={config.train.batch_size} must divide by the {jax.process_count()} "
                        "processes")
    return config.train.batch_size // jax.process_count()
