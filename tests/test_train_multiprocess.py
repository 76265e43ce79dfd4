"""Two JAX processes on localhost (2 CPU devices each, gloo collectives, a local coordinator) train through the CLI
on a co-training mixture of every source kind (real collected GridWorld-CE trajectories, whose windows fall into
different length buckets, PyAV-encoded video QA, ScanNet-style jpg scenes and MMC4 documents, each with a bad
item): one job forms, the loss falls, both processes compute the same losses, checkpoints are written, the losses
equal a one-process run on the same global batches, the per-source metrics add up to the step's, and a run killed
after a checkpoint (and during the next save) resumes to the losses of the uninterrupted run. Without an agreed
bucket per step the processes would build global arrays of different shapes and abort in the first mismatched
collective."""

import os
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest
from cotrain_helpers import mixture_overrides
from multihost_helpers import (
    OVERRIDES,
    STEPS,
    free_port,
    gridworld_data,
    losses,
    process_records,
    run_env,
    xla_flags,
)
from train_helpers import ROOT, TINY

from streamvln_jax.config import load_config
from streamvln_jax.data import windows
from streamvln_jax.data.pipeline import make_train_pipeline, pad_batch
from streamvln_jax.text.tokenizer import load_tokenizer, special_ids
from streamvln_jax.train.batches import AgreedShapes

TRAIN = [sys.executable, "-m", "streamvln_jax.cli", "train", "--config", TINY, "--no-progress", "--record-batches",
         *OVERRIDES]
TIMEOUT = 600


@pytest.fixture(scope="module")
def mixture(tmp_path_factory):
    """(mixture overrides, tokenizer folder): the GridWorld-CE trajectories and one source of every other kind,
    equal weights (each source a quarter of the samples)."""
    data, tok = gridworld_data(tmp_path_factory)
    return mixture_overrides(str(tmp_path_factory.mktemp("mixture")), data, weight=1.0), tok


def _two_processes(env: dict, mix: list[str], tok: str, out) -> list[str]:
    port = free_port()
    cmd = TRAIN + [*mix, "--tokenizer", tok, "--out", str(out), "--coordinator", f"localhost:{port}",
                   "--num-processes", "2"]
    procs = [subprocess.Popen(cmd + ["--process-id", str(i)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for i in range(2)]
    try:
        logs = [p.communicate(timeout=TIMEOUT)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], "\n---\n".join(log[-3000:] for log in logs)
    return logs


@pytest.fixture(scope="module")
def runs(tmp_path_factory, mixture):
    mix, tok = mixture
    root = tmp_path_factory.mktemp("train_multiprocess")
    env2 = run_env(tmp_path_factory, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(2))
    two_logs = _two_processes(env2, mix, tok, root / "two")

    # One process with the same 4 devices and mesh: the same global batches, rows in another order.
    env1 = run_env(tmp_path_factory, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(4))
    one = subprocess.run(TRAIN + [*mix, "--tokenizer", tok, "--out", str(root / "one")], cwd=ROOT,
                         env=env1, capture_output=True, text=True, timeout=TIMEOUT)
    assert one.returncode == 0, one.stderr[-3000:]

    # Killed after the step-2 checkpoint, during the step-4 save (orbax had not renamed its tmp folder yet).
    ckpts = root / "killed" / "checkpoints"
    shutil.copytree(root / "two" / "checkpoints", ckpts)
    os.rename(ckpts / str(STEPS), ckpts / f"{STEPS}.orbax-checkpoint-tmp-1765650000000000")
    shutil.rmtree(ckpts / f"{STEPS}.orbax-checkpoint-tmp-1765650000000000" / "state")
    resumed_logs = _two_processes(env2, mix, tok, root / "killed")
    return {"tok": tok, "root": root, "two_logs": two_logs, "resumed_logs": resumed_logs}


def _local_pipelines(mixture, n, *overrides):
    mix, tok = mixture
    config = load_config(TINY, [*OVERRIDES, *mix, *overrides])
    tokenizer = load_tokenizer(tok)
    return [make_train_pipeline(config, tokenizer, [], batch_size=4 // n, shard_index=i, shard_count=n)
            for i in range(n)]


def test_the_data_puts_the_processes_in_different_buckets(mixture):
    """The precondition of the multi-process tests: on their own, the two shards would pick different buckets."""
    its = [iter(p.dataset) for p in _local_pipelines(mixture, 2)]
    buckets = [[next(it)["input_ids"].shape[1] for _ in range(STEPS)] for it in its]
    assert buckets[0] != buckets[1], buckets


def _rows(batches):
    return {(int(k), *i): tuple(x[m]) for b in batches for k, i, x, m in
            zip(b["source"], b["sample_ids"], b["input_ids"], b["attention_mask"])}


@pytest.mark.parametrize("order", ["proportional", "task_grouped"])
def test_shards_of_two_processes_hold_the_one_process_batches(mixture, order):
    """Step s of two processes is the same set of samples, with the same tokens, as step s of one process (a bad
    item replaced by the same substitute on both), and a task-grouped step is one source on both processes."""
    (one,), two = _local_pipelines(mixture, 1, f"mixture.order={order}"), \
        _local_pipelines(mixture, 2, f"mixture.order={order}")
    assert one.batches_per_epoch == two[0].batches_per_epoch == two[1].batches_per_epoch
    it1, its2 = iter(one.dataset), [iter(p.dataset) for p in two]
    for _ in range(2 * STEPS):
        b1, parts = next(it1), [next(it) for it in its2]
        assert _rows([b1]) == _rows(parts)
        if order == "task_grouped":
            assert len({int(k) for b in parts for k in b["source"]}) == 1


class ThreadAllgather:
    """process_allgather for n threads standing in for processes."""

    def __init__(self, n):
        self.barrier, self.slots = threading.Barrier(n, timeout=120), [None] * n

    def for_rank(self, rank):
        def gather(local):
            self.slots[rank] = local
            self.barrier.wait()
            out = np.stack(self.slots)
            self.barrier.wait()  # every rank has read before the next round writes
            return out
        return gather


def test_agreed_shapes_pad_every_process_to_the_step_bucket_and_resume_exactly(mixture):
    pipelines, pad = _local_pipelines(mixture, 2), special_ids(load_tokenizer(mixture[1])).pad
    gather, out = ThreadAllgather(2), [[], []]

    def process(rank, steps=7):
        local = iter(pipelines[rank].dataset)
        agreed = AgreedShapes(iter(pipelines[rank].dataset), pad, lookahead=3, allgather=gather.for_rank(rank))
        for step in range(steps):
            if step == 4:  # a resume from the state at step 4 (in the middle of a read-ahead of 3)
                state = agreed.get_state()
                agreed = AgreedShapes(iter(pipelines[rank].dataset), pad, lookahead=3,
                                      allgather=gather.for_rank(rank))
                agreed.set_state(state)
            out[rank].append((next(local), next(agreed)))

    threads = [threading.Thread(target=process, args=(r,)) for r in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert all(len(o) == 7 for o in out)
    for (raw0, got0), (raw1, got1) in zip(*out):
        bucket = max(raw0["input_ids"].shape[1], raw1["input_ids"].shape[1])
        for raw, got in ((raw0, got0), (raw1, got1)):
            assert got["input_ids"].shape == (2, bucket)
            np.testing.assert_array_equal(got["sample_ids"], raw["sample_ids"])  # the same rows, only padded
            np.testing.assert_array_equal(got["input_ids"][:, :raw["input_ids"].shape[1]], raw["input_ids"])
    assert any(a[0]["input_ids"].shape != b[0]["input_ids"].shape for a, b in zip(*out))  # padding happened


def test_padding_to_the_agreed_bucket_equals_collating_to_it(mixture):
    (pipeline,) = _local_pipelines(mixture, 1)
    batch = next(iter(pipeline.dataset))  # its rows, un-padded, are collated again below
    pad = special_ids(load_tokenizer(mixture[1])).pad
    n = batch["attention_mask"].sum(1)
    samples = [{"input_ids": batch["input_ids"][r, :n[r]], "labels": batch["labels"][r, :n[r]],
                "visual_index": batch["visual_index"][r, :n[r]], "frames": batch["frames"][r, batch["frame_mask"][r]],
                "frame_roles": batch["frame_roles"][r, batch["frame_mask"][r]], "sample_id": batch["sample_ids"][r],
                "source": batch["source"][r]} for r in range(len(n))]
    size, slots = batch["frames"].shape[2], batch["frames"].shape[1]
    small = windows.collate(samples, [232, 256], slots, size, pad)
    big = windows.collate(samples, [512], slots, size, pad)
    padded = pad_batch(small, {k: v.shape for k, v in big.items()}, pad)
    assert small["input_ids"].shape[1] < 512
    for key in big:
        np.testing.assert_array_equal(padded[key], big[key], err_msg=key)


def test_one_job_forms_and_the_loss_falls(runs):
    for i, log in enumerate(runs["two_logs"]):
        assert f"process {i} of 2" in log and "of 4; mesh data=1 x fsdp=2 x tensor=2 (4 devices)" in log, log[-2000:]
    two = losses(runs["root"] / "two")
    assert sorted(two) == list(range(1, STEPS + 1))
    assert all(np.isfinite(v) for v in two.values()) and two[STEPS] < 0.9 * two[1], two


def test_both_processes_compute_the_same_losses_on_their_own_rows(runs):
    records = process_records(runs["root"] / "two")
    assert sorted(records) == [0, 1]
    for step in range(1, STEPS + 1):
        a, b = records[0][step], records[1][step]
        assert a["loss"] == b["loss"], step  # one global computation
        assert a["shapes"] == b["shapes"], step  # the agreed bucket
        assert not {tuple(r) for r in a["sample_ids"]} & {tuple(r) for r in b["sample_ids"]}, step


def test_per_source_metrics_add_up_to_the_step_and_every_source_trains(runs):
    """Tolerance: relative 1e-5 (float32 sums of the same per-row losses in another order)."""
    from streamvln_jax.train.monitor import read_metrics

    records = read_metrics(runs["root"] / "two" / "metrics.jsonl")
    names = ("nav", "video_qa", "scanqa", "mmc4")
    for r in records:
        present = [n for n in names if f"loss/{n}" in r]
        assert sum(r[f"samples/{n}"] for n in present) == 4 and sum(r[f"tokens/{n}"] for n in present) == r["tokens"]
        weights = [r[f"supervised_tokens/{n}"] for n in present]
        mean = sum(r[f"loss/{n}"] * w for n, w in zip(present, weights)) / sum(weights)
        assert mean == pytest.approx(r["loss"], rel=1e-5), r["step"]
    assert {n for r in records for n in names if f"loss/{n}" in r} == set(names)
    assert all(records[-1][f"skipped/{n}"] == 0 for n in ("nav", "scanqa"))  # this process's replaced items
    one = read_metrics(runs["root"] / "one" / "metrics.jsonl")[-1]  # one process meets both corrupt files by step 4
    assert one["skipped/video_qa"] >= 1 and one["skipped/mmc4"] >= 1 and one["skipped/nav"] == 0


def test_checkpoints_are_written_with_one_data_state_per_process(runs):
    ckpts = runs["root"] / "two" / "checkpoints"
    for step in (2, STEPS):
        assert (ckpts / str(step) / "state").is_dir()
        assert sorted(p.name for p in (ckpts / str(step) / "data").glob("*.json")) == \
            ["process_0-of-2.json", "process_1-of-2.json"]
    assert (runs["root"] / "two" / "model.yaml").exists()


def test_two_processes_match_one_process_on_the_same_global_batches(runs):
    """Tolerance: relative 1e-5 (the same float32 program on 4 devices; only the rows' order differs)."""
    two, one = process_records(runs["root"] / "two"), process_records(runs["root"] / "one")
    for step in range(1, STEPS + 1):
        ids = sorted(tuple(r) for p in (0, 1) for r in two[p][step]["sample_ids"])
        assert ids == sorted(tuple(r) for r in one[0][step]["sample_ids"]), step
        assert two[0][step]["loss"] == pytest.approx(one[0][step]["loss"], rel=1e-5), step


def test_a_killed_run_resumes_to_the_losses_of_the_uninterrupted_run(runs):
    assert "resumed from step 2" in runs["resumed_logs"][0], runs["resumed_logs"][0][-2000:]
    first, resumed = process_records(runs["root"] / "two"), process_records(runs["root"] / "killed")
    for p in (0, 1):
        assert sorted(resumed[p]) == list(range(3, STEPS + 1))
        for step in range(3, STEPS + 1):
            assert resumed[p][step]["batch"] == first[p][step]["batch"], (p, step)  # the same batch contents
            assert resumed[p][step]["loss"] == pytest.approx(first[p][step]["loss"], rel=1e-6), (p, step)


class _ListIterator:
    def __init__(self, batches):
        self.batches, self.i = batches, 0

    def __next__(self):
        self.i += 1
        return self.batches[self.i - 1]

    def get_state(self):
        return {"i": self.i}

    def set_state(self, state):
        self.i = state["i"]


def test_agreed_shapes_refuse_what_padding_cannot_fix():
    from streamvln_jax.errors import UserError

    mine = {"input_ids": np.zeros((2, 8), np.int32)}

    def elsewhere(shape):  # another process drew a batch of `shape`
        return lambda local: np.stack([local, np.asarray([[2, *shape]] * len(local))])

    with pytest.raises(UserError, match="no pad id"):  # a fixed-shape source whose shapes differ anyway
        next(AgreedShapes(_ListIterator([mine] * 4), None, allgather=elsewhere((2, 16))))
    with pytest.raises(UserError, match="per-process batch size"):
        next(AgreedShapes(_ListIterator([mine] * 4), 0, allgather=elsewhere((3, 8))))
    padded = next(AgreedShapes(_ListIterator([mine] * 4), 7, allgather=elsewhere((2, 16))))
    assert padded["input_ids"].shape == (2, 16) and (padded["input_ids"][:, 8:] == 7).all()


def test_per_row_losses_of_accumulated_micro_batches_return_to_batch_order():
    """The step's per-row losses (per-source metrics) come back from the accumulation scan as [accum, B/accum];
    the step undoes split_micro_batches with swapaxes + reshape."""
    from streamvln_jax.train.step import split_micro_batches

    rows = np.arange(12)
    micro = np.asarray(split_micro_batches({"r": rows}, 3, None)["r"])  # micro-batch a = rows a, a+3, ...
    assert micro[1].tolist() == [1, 4, 7, 10]
    np.testing.assert_array_equal(micro.swapaxes(0, 1).reshape(-1), rows)
