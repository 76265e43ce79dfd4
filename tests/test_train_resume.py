"""End to end on the data pipeline (release-format folder, real JPEG frames, tiny tokenizer): the loss falls,
the outputs exist and load; a run killed after the step-6 checkpoint, during the step-12 save, resumes through the
CLI from step 6 and reproduces the losses and batches of the uninterrupted run."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from streamvln_jax.data.pipeline import make_train_pipeline
from streamvln_jax.model import load_pretrained
from streamvln_jax.testing import ONE_LAYER
from streamvln_jax.text.tokenizer import load_tokenizer
from streamvln_jax.train.monitor import read_metrics
from streamvln_jax.train.trainer import RunOptions, run_training
from multihost_helpers import xla_flags
from train_helpers import ROOT, SMALL_WINDOWS, TINY, small_window_config, write_action_coded_dataset, write_tokenizer

STEPS = 24
# One layer each: the run and the CLI's resume compile the same step in two processes (the worker's 8 fake devices
# and the CLI's 1 give two compilation-cache keys).
OVERRIDES = [*ONE_LAYER, "train.batch_size=4", f"train.steps={STEPS}",
             "train.checkpoint_every=6", "train.keep_checkpoints=0", "train.warmup_ratio=0.1", "mesh.fsdp=1",
             "train.log_every=100"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_resume")
    data = write_action_coded_dataset(root / "data", episodes=4, length=12)
    tok_dir = write_tokenizer(root / "tokenizer")
    config = small_window_config(*OVERRIDES, f"data.folders={data}")  # as the CLI's --data sets it
    tokenizer = load_tokenizer(tok_dir)
    pipeline = make_train_pipeline(config, tokenizer, [data], batch_size=4, seed=config.data.seed)
    options = RunOptions(total_steps=STEPS, record_batches=True, progress=False, num_devices=1)
    result = run_training(config, lambda: iter(pipeline.dataset), root / "run_a", options, tokenizer)
    return root, data, tok_dir, result


def test_loss_falls_and_outputs_load(uninterrupted):
    root, _, _, result = uninterrupted
    losses = np.array([result.losses[s] for s in range(1, STEPS + 1)])
    assert np.all(np.isfinite(losses))
    assert losses[-4:].mean() < 0.6 * losses[:4].mean(), losses
    out = root / "run_a"
    records = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))
    assert all(r["tokens_per_s"] > 0 and r["grad_norm"] > 0 for r in records)
    # Steps overlap (the next is dispatched before this one is awaited), yet their times tile the run: no step's
    # time exceeds the time between its end and the previous step's end.
    gaps = np.diff([r["time"] for r in records])
    times = np.array([r["step_time"] for r in records[1:]])
    assert np.all(times > 0) and np.all(times <= gaps + 1e-3), np.c_[times, gaps]
    assert (out / "loss.png").stat().st_size > 0 and any((out / "tb").iterdir())
    model_cfg, params = load_pretrained(out)  # what eval loads
    assert model_cfg == small_window_config(*OVERRIDES).model
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
    # host arrays, not the training mesh's: eval's programs then serve trained and untrained checkpoints alike
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(params))
    load_tokenizer(out)  # the tokenizer travels with the model


def test_killed_run_resumes_from_last_complete_checkpoint_via_cli(uninterrupted):
    root, data, tok_dir, result = uninterrupted
    run_b = root / "run_b"
    shutil.copytree(root / "run_a" / "checkpoints", run_b / "checkpoints")
    ckpts = run_b / "checkpoints"
    for step in (18, 24):
        shutil.rmtree(ckpts / str(step))
    # The step-12 save was under way when the process died: orbax had not renamed its tmp folder yet.
    partial = ckpts / "12.orbax-checkpoint-tmp-1765650000000000"
    os.rename(ckpts / "12", partial)
    shutil.rmtree(partial / "state")
    env = dict(os.environ, XLA_FLAGS=xla_flags(1), JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "streamvln_jax.cli", "train", "--config", TINY, "--data", data, "--tokenizer",
           tok_dir, "--out", str(run_b), "--no-progress", "--record-batches", *SMALL_WINDOWS, *OVERRIDES]
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed from step 6" in proc.stdout
    resumed = {r["step"]: r for r in read_metrics(run_b / "metrics.jsonl")}
    assert sorted(resumed) == list(range(7, STEPS + 1))
    first = {r["step"]: r for r in read_metrics(root / "run_a" / "metrics.jsonl")}
    for step in range(7, STEPS + 1):
        assert resumed[step]["loss"] == pytest.approx(first[step]["loss"], rel=1e-6, abs=1e-7), step
        assert resumed[step]["batch"] == first[step]["batch"], step  # the same batch contents (hash)
    _, pa = load_pretrained(root / "run_a")
    _, pb = load_pretrained(run_b)
    for a, b in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-6)


def test_a_resume_with_a_changed_config_is_refused_unless_the_change_is_allowed(uninterrupted, tmp_path, capsys):
    """The saved config is compared with the new one: run-changing keys are an error listing each; a deliberate
    change (--allow-change) resumes and is logged in metrics.jsonl; logging keys pass."""
    from streamvln_jax import cli

    root, data, tok_dir, _ = uninterrupted
    run_c = tmp_path / "run_c"
    shutil.copytree(root / "run_a" / "checkpoints", run_c / "checkpoints")
    other_data = write_action_coded_dataset(tmp_path / "other_data", episodes=2, length=12, seed=1)
    base = ["train", "--config", TINY, "--tokenizer", tok_dir, "--out", str(run_c), "--no-progress", *SMALL_WINDOWS,
            *OVERRIDES, "train.log_every=1", "mesh.fsdp=4", "mesh.tensor=2"]  # logging, mesh: the run is the same
    assert cli.main([*base, "--data", other_data, "train.steps=30", "train.learning_rate=1e-2"]) == 2
    err = capsys.readouterr().err
    for change in (f"data.folders: ('{data}',) in the checkpoint, ('{other_data}',) now",
                   "train.steps: 24 in the checkpoint, 30 now",
                   "train.learning_rate: 0.001 in the checkpoint, 0.01 now"):
        assert change in err
    assert "--allow-change data.folders,train.steps,train.learning_rate" in err and "log_every" not in err
    assert cli.main([*base, "--data", data, "train.steps=30", "--allow-change", "train.steps",
                     "--stop-after", "24"]) == 0
    assert "trained to step 24 of 30, resumed from step 24" in capsys.readouterr().out
    with open(run_c / "metrics.jsonl") as f:
        events = [json.loads(line) for line in f]
    assert events == [{"step": 24, "event": "resume_changes", "resume_changes": {"train.steps": [24, 30]}}]


def test_a_section_added_since_the_checkpoint_counts_as_its_default():
    from streamvln_jax.config import Config, to_dict
    from streamvln_jax.train.trainer import resume_changes

    saved = to_dict(Config())
    del saved["mixture"]  # a run written before the section existed trained with its defaults
    assert resume_changes(saved, Config()) == {}
    changed = Config(mixture=dataclasses.replace(Config().mixture, order="task_grouped"))
    assert resume_changes(saved, changed) == {"mixture.order": ("proportional", "task_grouped")}
