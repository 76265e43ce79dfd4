"""Train-step benchmark. Five modes, each prints a table (ratios against a baseline of the same run) and writes JSON.

  python tools/bench_train.py --tiny          step time / tokens/s of the tiny config on this machine
                                              (baseline remat=none; remat=full; grad_accum=2)
  python tools/bench_train.py --memory        per-device memory of the 7B train step, 8 fake CPU devices, FSDP,
                                              from AOT compiles on abstract inputs, remat none vs full
  python tools/bench_train.py --gpu-mfu       reduced-depth model at 7B width, bf16, on the local accelerator
                                              (also --gpu-7b; tools/gpu_check.sh runs it):
                                              step time, tokens/s, MFU (keep it under ~3 minutes)
  python tools/bench_train.py --vs-torch      ours against the official approach (transformers' LlavaOnevision
                                              + torch AdamW, eager and torch.compile; train/torch_step.py) on
                                              the same converted weights and real batch, alternating, in worker
                                              processes pinned to the same cores: p50/p90 step, tokens/s, MFU,
                                              peak RSS, first step apart, and the equal-work check (step 1's loss
                                              and updated weights). --sizes tiny,mid (Qwen2-0.5B widths, 2+2
                                              layers, 384 px) or 7b (7B width, 2+2 layers, bf16; a GPU's)
  python tools/bench_train.py --padding       padding share of real windows with the length buckets, the best
                                              buckets of the same count, and our tiny step on the same windows at
                                              both row lengths

--memory numbers come from XLA:CPU's buffer assignment (fake CPU devices), which upcasts bf16 matmuls and
schedules differently from XLA:GPU/TPU: read them as relative (remat vs not), not as GPU HBM. It compiles
reduced-depth models (LLM and tower at 1 and 2 layers) at full width and extrapolates linearly
to the full depth (28 LLM / 26 tower layers): a full-depth 7B compile on 2 CPU cores takes too long. The
state part (params + Adam moments) is exact from the param count; temporaries are the extrapolated part.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path


def _set_devices(n: int) -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _table(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    print(" | ".join(f"{c:>18}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]:>18.4g}" if isinstance(r[c], float) else f"{str(r[c]):>18}" for c in cols))


def _synthetic_batch(config, rows: int, seq_len: int, frames: int):

    from streamvln_jax.train.synthetic import SyntheticWindows

    return next(SyntheticWindows(config, rows, num_windows=rows, frames=frames, seq_len=seq_len))


def bench_tiny(steps: int) -> list[dict]:
    import jax

    from streamvln_jax.config import load_config
    from streamvln_jax.train import monitor, optimizer as opt_lib, sharding as shd, step as step_lib

    rows = []
    variants = [("remat=none", []), ("remat=full", ["model.remat=full"]), ("grad_accum=2", ["train.grad_accum=2"])]
    for name, extra in variants:
        config = load_config("configs/tiny.yaml", ["mesh.fsdp=1", "train.batch_size=8", *extra])
        mesh = shd.make_mesh(config.mesh, jax.devices()[:1])
        optimizer = opt_lib.make_optimizer(config.train, 100, config.model)
        state = step_lib.init_state(config, mesh, optimizer)
        fn = step_lib.make_train_step(config, mesh, optimizer, 100)
        host = _synthetic_batch(config, 8, 512, 8)
        batch = shd.global_batch(mesh, step_lib.select_batch(host))
        t0 = time.perf_counter()
        state, m = fn(state, batch)
        jax.block_until_ready(m)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(steps):
            state, m = fn(state, batch)
        jax.block_until_ready(m)
        dt = (time.perf_counter() - t0) / steps
        tokens = float(host["attention_mask"].sum())
        rows.append({"variant": name, "first_step_s": compile_s, "step_s": dt, "tokens_per_s": tokens / dt,
                     "gflops_per_s": monitor.batch_flops(config, host) / dt / 1e9})
    base = rows[0]["step_s"]
    for r in rows:
        r["step_ratio"] = r["step_s"] / base
    _table("tiny config, one CPU device, batch 8 x 512 tokens x 8 frames (baseline remat=none)", rows,
           ["variant", "first_step_s", "step_s", "step_ratio", "tokens_per_s", "gflops_per_s"])
    return rows


def _config_7b(llm_layers: int, vision_layers: int, remat: str, batch: int):
    from streamvln_jax.config import load_config

    config = load_config("configs/streamvln_7b.yaml", [f"train.batch_size={batch}", f"model.remat={remat}"])
    model = dataclasses.replace(config.model,
                                llm=dataclasses.replace(config.model.llm, num_layers=llm_layers),
                                vision=dataclasses.replace(config.model.vision, num_layers=vision_layers))
    return dataclasses.replace(config, model=model)


def _abstract_batch(config, mesh, rows: int, seq_len: int, frames: int):
    import jax
    import jax.numpy as jnp

    from streamvln_jax import sharding as shd

    s = config.model.vision.image_size
    shapes = {"input_ids": ((rows, seq_len), jnp.int32), "labels": ((rows, seq_len), jnp.int32),
              "attention_mask": ((rows, seq_len), jnp.bool_), "positions": ((rows, seq_len), jnp.int32),
              "visual_index": ((rows, seq_len), jnp.int32), "frames": ((rows, frames, s, s, 3), jnp.uint8),
              "frame_mask": ((rows, frames), jnp.bool_)}
    return {k: jax.ShapeDtypeStruct(shape, dt, sharding=shd.batch_sharding(mesh, len(shape)))
            for k, (shape, dt) in shapes.items()}


def _memory_of(llm_layers, vision_layers, remat, devices, seq_len, frames):

    from streamvln_jax.train import optimizer as opt_lib, sharding as shd, step as step_lib

    config = _config_7b(llm_layers, vision_layers, remat, batch=len(devices))
    mesh = shd.make_mesh(config.mesh, devices)
    optimizer = opt_lib.make_optimizer(config.train, 1000, config.model)
    shardings = step_lib.state_shardings(config, mesh, optimizer)
    fn = step_lib.make_train_step(config, mesh, optimizer, 1000, shardings)
    t0 = time.perf_counter()
    compiled = fn.lower(step_lib.abstract_state(config, optimizer, shardings),
                        _abstract_batch(config, mesh, len(devices), seq_len, frames)).compile()
    mem = compiled.memory_analysis()
    return {"args": mem.argument_size_in_bytes, "temp": mem.temp_size_in_bytes,
            "out": mem.output_size_in_bytes, "alias": mem.alias_size_in_bytes,
            "compile_s": time.perf_counter() - t0}


def bench_memory(seq_len: int, frames: int) -> list[dict]:
    import jax

    from streamvln_jax.model.params import abstract_params, count_params

    devices = jax.devices()[:8]
    full_llm, full_vis = 28, 26
    rows = []
    gib = 2.0**30
    for remat in ("none", "full"):
        full = _config_7b(full_llm, full_vis, remat, 8)
        m1 = _memory_of(1, 1, remat, devices, seq_len, frames)
        m2 = _memory_of(2, 2, remat, devices, seq_len, frames)
        n = count_params(abstract_params(full.model))
        state = 3 * 4 * n / len(devices)  # float32 master + Adam mu, nu; FSDP over 8 devices
        # temporaries grow with depth (saved activations per layer); extrapolate from depth 1 -> 2. A layer saves
        # at least its bf16 residual carry [tokens, hidden] (all that remat=full keeps); CPU buffer assignment
        # can make depth 2 smaller than depth 1 under remat, so the slope is floored at that carry.
        carry = seq_len * full.model.llm.hidden_size * 2
        per_layer = max(m2["temp"] - m1["temp"], carry)
        temp = m1["temp"] + per_layer * (full_llm - 1)  # the tower's layers are folded into the same slope
        rows.append({"remat": remat, "state_gib": state / gib, "temp_d1_gib": m1["temp"] / gib,
                     "temp_d2_gib": m2["temp"] / gib, "temp_full_est_gib": temp / gib,
                     "total_est_gib": (state + temp) / gib, "compile_s": m1["compile_s"] + m2["compile_s"]})
    base = rows[0]["total_est_gib"]
    for r in rows:
        r["ratio"] = r["total_est_gib"] / base
    _table(f"7B train step, per device, 8 devices FSDP, 1 window x {seq_len} tokens x {frames} frames per device "
           "(baseline remat=none; full depth extrapolated from depth 1 and 2)", rows,
           ["remat", "state_gib", "temp_d1_gib", "temp_d2_gib", "temp_full_est_gib", "total_est_gib", "ratio",
            "compile_s"])
    return rows


def bench_gpu_mfu(steps: int, layers: int, seq_len: int, frames: int, batch: int) -> list[dict]:
    import jax

    from streamvln_jax.train import monitor, optimizer as opt_lib, sharding as shd, step as step_lib

    rows = []
    peak = monitor.peak_flops(jax.devices()[0].device_kind)
    for remat in ("full", "none"):
        config = _config_7b(layers, layers, remat, batch)
        mesh = shd.make_mesh(config.mesh, jax.devices()[:1])
        optimizer = opt_lib.make_optimizer(config.train, 1000, config.model)
        state = step_lib.init_state(config, mesh, optimizer)
        fn = step_lib.make_train_step(config, mesh, optimizer, 1000)
        host = _synthetic_batch(config, batch, seq_len, frames)
        host["attention_mask"][:] = True  # count the whole window as real tokens
        host["frame_mask"][:] = True
        batch_dev = shd.global_batch(mesh, step_lib.select_batch(host))
        try:
            state, m = fn(state, batch_dev)
            jax.block_until_ready(m)
            t0 = time.perf_counter()
            for _ in range(steps):
                state, m = fn(state, batch_dev)
            jax.block_until_ready(m)
        except Exception as e:  # out of memory without remat is a result, not a crash
            rows.append({"remat": remat, "step_s": float("nan"), "tokens_per_s": float("nan"), "tflops": float("nan"),
                         "mfu": float("nan"), "note": type(e).__name__})
            continue
        dt = (time.perf_counter() - t0) / steps
        flops = monitor.batch_flops(config, host)
        rows.append({"remat": remat, "step_s": dt, "tokens_per_s": batch * seq_len / dt, "tflops": flops / dt / 1e12,
                     "mfu": flops / dt / peak if peak else float("nan"), "note": ""})
    base = rows[0]["step_s"]
    for r in rows:
        r["ratio"] = r["step_s"] / base
    _table(f"{jax.devices()[0].device_kind}: 7B width, {layers} LLM + {layers} tower layers, bf16, batch {batch} x "
           f"{seq_len} tokens x {frames} frames (baseline remat=full)", rows,
           ["remat", "step_s", "ratio", "tokens_per_s", "tflops", "mfu", "note"])
    return rows


# ------------------------------------------------------------------------------------------------ --vs-torch

VS_BATCH = {"tiny": 8, "mid": 1, "7b": 1}  # windows per step: the tiny config's batch; one 384 px window beyond
VS_7B_LAYERS = 2  # --vs-torch 7b: LLM and tower depth at 7B width (one GPU)
QWEN2_FILES = "tests/data/qwen2_tokenizer"


def vs_torch_config(size: str, batch: int, overrides=()):
    """(config, tokenizer) of a --vs-torch size: the tiny config; Qwen2-0.5B widths (convert/tiny_writer.MID)
    at 2 LLM + 2 SigLIP layers, 384 px frames, the real Qwen2 tokenizer and the 7B config's length buckets; or
    "7b": configs/streamvln_7b.yaml (bf16 compute, float32 master, remat full) at VS_7B_LAYERS + VS_7B_LAYERS.
    Without warm-up (the first step must move the weights); tiny and mid use configs/tiny.yaml's train section."""
    from streamvln_jax.config import load_config
    from streamvln_jax.convert.tiny_writer import MID
    from streamvln_jax.sim.episodes_gen import instruction_corpus
    from streamvln_jax.text.tokenizer import build_qwen2_tokenizer, build_tiny_tokenizer

    common = ["mesh.fsdp=1", f"train.batch_size={batch}", "train.warmup_ratio=0", *overrides]
    if size == "tiny":
        config = load_config("configs/tiny.yaml", common)
        return config, build_tiny_tokenizer(instruction_corpus(), vocab_size=config.model.llm.vocab_size)
    tok = build_qwen2_tokenizer(f"{QWEN2_FILES}/vocab.json", f"{QWEN2_FILES}/merges.txt")
    if size == "7b":
        config = _config_7b(VS_7B_LAYERS, VS_7B_LAYERS, "full", batch)
        return dataclasses.replace(config, train=load_config("configs/streamvln_7b.yaml", common).train), tok
    config = load_config("configs/tiny.yaml", ["data.length_buckets=[2048,3072,4096]", *common])
    model = dataclasses.replace(MID, llm=dataclasses.replace(MID.llm, num_layers=2),
                                vision=dataclasses.replace(MID.vision, num_layers=2), remat=config.model.remat)
    return dataclasses.replace(config, model=model), tok


def collect_trajectories(out: str, scenes: int = 6, episodes: int = 8) -> str:
    """Oracle trajectories on GridWorld-CE scenes, as the quickstart collects them (once; reused after)."""
    from streamvln_jax import quickstart
    from streamvln_jax.config import load_config

    folder = os.path.join(out, "trajectories")
    if not os.path.exists(os.path.join(folder, "annotations.json")):
        data = os.path.join(out, "data")
        quickstart._make_data(data, {"scenes": scenes, "episodes": episodes}, 0)
        train_eps, _ = quickstart._episodes(data)
        quickstart._collect(train_eps, os.path.join(data, "scenes"), folder, load_config("configs/tiny.yaml"))
    return folder


def real_samples(config, tokenizer, folder: str) -> list[dict]:
    """Every window of the trajectories in `folder`, built as the training pipeline builds it (no augmentation)."""
    import numpy as np

    from streamvln_jax.data import pipeline, trajectories, windows

    data = trajectories.load_trajectories([folder])
    geometry = pipeline.geometry_from_config(config)
    specs = windows.window_specs([e.actions for e in data.episodes], [len(e.instructions) for e in data.episodes],
                                 geometry.num_frames)
    builder = pipeline.WindowBuilder(episodes=data.episodes, tokenizer=tokenizer, geometry=geometry,
                                     max_tokens=max(config.data.length_buckets))
    out = []
    for i, spec in enumerate(specs):
        sample = builder(np.asarray(spec, np.int32), np.random.default_rng(i))
        if pipeline.SKIPPED not in sample:
            out.append(sample)
    return out


def collate_rows(config, tokenizer, samples: list[dict]) -> dict:
    from streamvln_jax.data import pipeline, windows
    from streamvln_jax.text.dialogue import special_ids

    geometry = pipeline.geometry_from_config(config)
    return windows.collate(samples, config.data.length_buckets, geometry.max_frames, geometry.image_size,
                           special_ids(tokenizer).pad)


def write_case(case_dir: str, config, batch: dict, seed: int = 0) -> None:
    """A random PyTorch checkpoint written by transformers (hf5: save_pretrained) and our conversion of it."""
    import numpy as np

    from streamvln_jax.convert.converter import convert
    from streamvln_jax.convert.tiny_writer import write_with_transformers

    os.makedirs(f"{case_dir}/torch", exist_ok=True)
    write_with_transformers(Path(f"{case_dir}/torch"), config.model, "hf5", seed, "float32", 1, {})
    convert(f"{case_dir}/torch", f"{case_dir}/ours", dtype="float32", overwrite=True, progress=False)
    np.savez(f"{case_dir}/batch.npz", **batch)


def _peak_reset() -> None:
    with open("/proc/self/clear_refs", "w") as f:  # "5": reset the peak RSS (VmHWM) to the current RSS
        f.write("5")


def _peak_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class OursWorker:
    """The jitted train step as `train` builds it, on the converted checkpoint."""

    def __init__(self, config, tokenizer, case_dir: str):
        import jax
        import numpy as np

        from streamvln_jax import sharding as shd
        from streamvln_jax.model import load_pretrained
        from streamvln_jax.train import optimizer as opt_lib, step as step_lib, trainer

        model_cfg, params = load_pretrained(f"{case_dir}/ours")
        self.config = dataclasses.replace(config, model=dataclasses.replace(
            model_cfg, remat=config.model.remat, dtype=config.model.dtype, param_dtype=config.model.param_dtype))
        self.mesh = shd.make_mesh(self.config.mesh, jax.devices()[:1])
        optimizer = opt_lib.make_optimizer(self.config.train, 1000, self.config.model)
        self.state = step_lib.init_state(self.config, self.mesh, optimizer, params)
        self.fn = step_lib.make_train_step(self.config, self.mesh, optimizer, 1000,
                                           weighted_tokens=trainer.weighted_tokens(self.config, tokenizer))
        self.host = dict(np.load(f"{case_dir}/batch.npz"))
        self.shd, self.step_lib, self.jax = shd, step_lib, jax

    def step(self, approach: str) -> float:
        batch = self.shd.global_batch(self.mesh, self.step_lib.select_batch(self.host))  # the copy train does
        self.state, metrics = self.fn(self.state, batch)
        self.jax.block_until_ready(self.state)
        return float(metrics["loss"])

    def params(self) -> dict:
        import jax
        import numpy as np

        return jax.tree.map(np.asarray, self.state.params)


class TorchWorker:
    """transformers' LlavaOnevision + torch AdamW (train/torch_step.py), eager and torch.compile sharing one model,
    optimizer and schedule (their steps alternate, so both keep training the same weights)."""

    def __init__(self, config, tokenizer, case_dir: str):
        import numpy as np
        import torch

        from streamvln_jax.train import torch_step

        torch.set_num_threads(len(os.sched_getaffinity(0)))
        self.device = "cuda" if torch.cuda.is_available() else "cpu"
        model = torch_step.load_model(f"{case_dir}/torch", self.device)
        dtype = config.model.dtype
        self.eager = torch_step.TorchTrainStep(model, config.train, 1000, compute_dtype=dtype)
        self.compiled = torch_step.TorchTrainStep(model, config.train, 1000, compile=True, compute_dtype=dtype)
        self.compiled.optimizer, self.compiled.scheduler = self.eager.optimizer, self.eager.scheduler
        self.inputs = torch_step.torch_inputs(dict(np.load(f"{case_dir}/batch.npz")), config.model.tokens_per_frame,
                                              self.device)
        self.model_cfg, self.torch_step, self.torch = config.model, torch_step, torch

    def step(self, approach: str) -> float:
        loss = (self.eager if approach == "torch_eager" else self.compiled).step(self.inputs)
        if self.device == "cuda":
            self.torch.cuda.synchronize()
        return loss

    def compile_loss(self) -> tuple[float, float]:
        """torch.compile's first call (forward + backward, no update): (seconds, loss), at the initial weights."""
        t0 = time.perf_counter()
        with self.torch.autocast(self.device, dtype=self.torch.bfloat16, enabled=self.compiled.autocast):
            loss = self.compiled.loss_fn(**self.inputs)
        loss.backward()
        self.eager.optimizer.zero_grad(set_to_none=True)
        return time.perf_counter() - t0, float(loss.detach())

    def params(self) -> dict:
        return self.torch_step.our_params(self.model_cfg, self.eager.model)


def run_worker(kind: str, size: str, batch: int, case_dir: str, overrides: list[str]) -> None:
    """The worker loop (a subprocess of the --vs-torch run): one JSON line in, one JSON line out."""
    import numpy as np

    config, tokenizer = vs_torch_config(size, batch, overrides)
    worker = (OursWorker if kind == "ours" else TorchWorker)(config, tokenizer, case_dir)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        out: dict = {}
        if cmd["op"] == "compile_loss":
            out["seconds"], out["loss"] = worker.compile_loss()
        elif cmd["op"] == "step":
            _peak_reset()
            t0 = time.perf_counter()
            out["loss"] = worker.step(cmd["approach"])
            out["seconds"] = time.perf_counter() - t0
            out["peak_rss_mib"] = _peak_mib()
        elif cmd["op"] == "save_params":
            np.savez(cmd["path"], **{"/".join(k): v for k, v in _flatten(worker.params())})
        print(json.dumps(out), flush=True)


def _flatten(tree: dict, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flatten(v, (*prefix, k))
        else:
            yield (*prefix, k), v


class _Worker:
    """A worker subprocess pinned to `cores`, importing streamvln_jax from `tree` (a source tree of this repo)."""

    def __init__(self, kind: str, size: str, batch: int, case_dir: str, cores: set[int], overrides: list[str],
                 tree: str):
        import subprocess

        cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind, "--vs-size", size, "--batch", str(batch),
               "--case", case_dir, "--cores", ",".join(map(str, sorted(cores))), "--tree", tree,
               *(["--override", *overrides] if overrides else [])]
        env = {**os.environ, "PYTHONPATH": tree}
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self._read()

    def _read(self) -> dict:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"bench worker exited with {self.proc.wait()}")
            if line.startswith("{"):
                return json.loads(line)

    def ask(self, **cmd) -> dict:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.proc.stdin.close()  # the worker's loop ends at end of input
        self.proc.wait()


def compare_params(ours_npz: str, torch_npz: str, init_npz: str) -> dict:
    """The two first updates (updated - initial weights): the largest elementwise difference as a share of the
    largest update (Adam's first step moves every weight by about the learning rate), and the worst leaf's
    ||ours - torch|| / ||torch|| over leaves whose update is not float noise (K biases get an exactly zero
    gradient in exact arithmetic, softmax ignores a per-query constant, so Adam's first step turns their
    rounding noise into noise-sized updates)."""
    import numpy as np

    ours, theirs, init = np.load(ours_npz), np.load(torch_npz), np.load(init_npz)
    deltas = {k: (ours[k].astype(np.float64) - init[k], theirs[k].astype(np.float64) - init[k]) for k in theirs.files}
    largest = max(float(np.abs(d_t).max()) for _, d_t in deltas.values())
    diff = max(float(np.abs(d_o - d_t).max()) for d_o, d_t in deltas.values())
    worst, worst_leaf = 0.0, ""
    for k, (d_o, d_t) in deltas.items():
        if np.abs(d_t).max() < 0.1 * largest:
            continue
        rel = float(np.linalg.norm(d_o - d_t) / np.linalg.norm(d_t))
        if rel > worst:
            worst, worst_leaf = rel, k
    return {"largest_update": largest, "update_max_diff_share": diff / largest, "update_rel_err": worst,
            "worst_leaf": worst_leaf}


def bench_vs_torch(size: str, batch: int, steps: int, trajectories: str, case_root: str, cores: set[int],
                   overrides: list[str], trees: dict[str, str]) -> dict:
    """`trees`: name -> source tree of each version of ours to run (the working tree as "ours"; a candidate's
    baseline as another), each its own worker; torch eager and torch.compile share one worker."""
    import numpy as np

    from streamvln_jax.train.torch_step import load_model, our_params

    config, tokenizer = vs_torch_config(size, batch, overrides)
    samples = real_samples(config, tokenizer, trajectories)
    picked = [samples[i] for i in np.random.default_rng(0).choice(len(samples), batch, replace=False)]
    host = collate_rows(config, tokenizer, picked)
    case_dir = f"{case_root}/{size}"
    write_case(case_dir, config, {k: v for k, v in host.items() if k != "sample_ids"})
    if size != "7b":
        init = our_params(config.model, load_model(f"{case_dir}/torch"))
        np.savez(f"{case_dir}/init.npz", **{"/".join(k): v for k, v in _flatten(init)})
        del init
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    workers = {name: _Worker("ours", size, batch, case_dir, cores, overrides, tree) for name, tree in trees.items()}
    workers["torch"] = _Worker("torch", size, batch, case_dir, cores, overrides, here)
    order = [*trees, "torch_eager", "torch_compile"]
    rows = {a: {"times": [], "rss": []} for a in order}
    compiled = workers["torch"].ask(op="compile_loss")  # at the initial weights, no update
    rows["torch_compile"]["first_step_s"] = compiled["seconds"]
    check = {"torch_compile_loss": compiled["loss"]}
    compare = size != "7b"  # 7B width: the loss only (three more 6 GB copies of the weights would not fit the slot)
    for a in [*trees, "torch_eager"]:  # step 1 of each from the same weights: the equal-work check
        w = workers.get(a, workers["torch"])
        r = w.ask(op="step", approach=a)
        rows[a]["first_step_s"] = r["seconds"]
        check[f"{a}_loss"] = r["loss"]
        if compare:
            w.ask(op="save_params", path=f"{case_dir}/{a}_step1.npz")
    for i in range(steps + 1):  # round 0 warms every approach up (torch.compile's backward graph, allocators)
        for a in order[i % len(order):] + order[:i % len(order)]:  # who goes first rotates
            r = workers.get(a, workers["torch"]).ask(op="step", approach=a)
            if i:
                rows[a]["times"].append(r["seconds"])
                rows[a]["rss"].append(r["peak_rss_mib"])
    for w in workers.values():
        w.close()
    for a in trees:
        got = compare_params(f"{case_dir}/{a}_step1.npz", f"{case_dir}/torch_eager_step1.npz",
                             f"{case_dir}/init.npz") if compare else {}
        got["loss_rel_err"] = abs(check[f"{a}_loss"] - check["torch_eager_loss"]) / abs(check["torch_eager_loss"])
        check[a] = got
    import jax

    from streamvln_jax.train import monitor

    tokens = float(host["attention_mask"].sum())
    flops = monitor.batch_flops(config, host)  # the model's FLOPs of the window: the same work for every approach
    peak = monitor.peak_flops(jax.devices()[0].device_kind)
    out = []
    for a in order:
        t = np.asarray(rows[a]["times"])
        p50 = float(np.percentile(t, 50))
        out.append({"approach": a, "first_step_s": rows[a]["first_step_s"], "p50_s": p50,
                    "p90_s": float(np.percentile(t, 90)), "tokens_per_s": tokens / p50,
                    "mfu": flops / p50 / peak if peak else float("nan"), "peak_rss_gib": max(rows[a]["rss"]) / 1024})
    best_torch = min(r["p50_s"] for r in out if r["approach"].startswith("torch"))
    for r in out:
        r["p50_vs_best_torch"] = r["p50_s"] / best_torch
    shape = {k: list(v.shape) for k, v in host.items() if k in ("input_ids", "frames")}
    title = (f"--vs-torch {size}: batch {shape}, {int(tokens)} real tokens, "
             f"{int((host['labels'] != -100).sum())} supervised, {int(host['frame_mask'].sum())} real frames; "
             f"{steps} alternating steps each on cores {sorted(cores)}")
    _table(title, out, ["approach", "first_step_s", "p50_s", "p90_s", "p50_vs_best_torch", "tokens_per_s", "mfu",
                        "peak_rss_gib"])
    print("equal work (step 1 from the same weights): " + json.dumps(check))
    return {"rows": out, "check": check, "shape": shape, "tokens": tokens}


# ------------------------------------------------------------------------------------------------ --padding


def padding_share(lengths, buckets, batch: int, draws: int, seed: int = 0) -> float:
    """Share of the computed token slots that are padding, over `draws` random batches of `batch` windows, each
    padded to the smallest bucket that holds its longest window (windows.collate)."""
    import numpy as np

    from streamvln_jax.data.windows import pick_bucket

    rng = np.random.default_rng(seed)
    lengths = np.asarray(lengths)
    real = computed = 0
    for _ in range(draws):
        rows = lengths[rng.choice(len(lengths), batch, replace=False)]
        real += int(rows.sum())
        computed += batch * pick_bucket(int(rows.max()), buckets)
    return 1 - real / computed


def best_buckets(lengths, count: int, batch: int, draws: int, step: int = 64) -> tuple[int, ...]:
    """The `count` buckets (multiples of `step`, the largest fitting the longest window) with the least padding."""
    import itertools

    top = -(-max(lengths) // step) * step
    lo = -(-min(lengths) // step) * step
    candidates = range(lo, top, step)
    return min((tuple(c) + (top,) for c in itertools.combinations(candidates, count - 1)),
               key=lambda b: padding_share(lengths, b, batch, draws))


def bench_padding(trajectories: str, draws: int) -> list[dict]:
    """Padding share of real windows with the configs' length buckets and with the best buckets of the same count;
    frame-slot share used; supervised share."""
    import numpy as np

    rows = []
    for size in ("tiny", "mid"):
        config, tokenizer = vs_torch_config(size, VS_BATCH[size])
        samples = real_samples(config, tokenizer, trajectories)
        lengths = [len(s["input_ids"]) for s in samples]
        frames = np.asarray([len(s["frames"]) for s in samples])
        supervised = np.asarray([(np.asarray(s["labels"]) != -100).sum() for s in samples])
        today = tuple(config.data.length_buckets)
        for batch in sorted({VS_BATCH[size], 8}):
            chosen = best_buckets(lengths, len(today), batch, draws)
            for name, buckets in (("today", today), ("chosen", chosen)):
                rows.append({"size": size, "batch": batch, "buckets": name + " " + ",".join(map(str, buckets)),
                             "windows": len(lengths), "len_min": min(lengths), "len_p50": float(np.median(lengths)),
                             "len_max": max(lengths), "padding_share": padding_share(lengths, buckets, batch, draws),
                             "frame_slots_used": float(frames.mean() / config.data.max_frames_per_sample),
                             "supervised_per_window": float(supervised.mean())})
    _table(f"padding share of real windows ({trajectories}), {draws} random batches each", rows,
           ["size", "batch", "buckets", "windows", "len_min", "len_p50", "len_max", "padding_share",
            "frame_slots_used", "supervised_per_window"])
    return rows


def bench_bucket_step(trajectories: str, buckets: tuple[int, ...], steps: int) -> list[dict]:
    """Our tiny step on the --vs-torch batch (the same 8 windows) collated to today's bucket and to the smallest of
    `buckets` that holds it, alternating from the same initial weights: step time and the first step's loss."""
    import jax
    import numpy as np

    from streamvln_jax import sharding as shd
    from streamvln_jax.train import optimizer as opt_lib, step as step_lib

    config, tokenizer = vs_torch_config("tiny", VS_BATCH["tiny"])
    samples = real_samples(config, tokenizer, trajectories)
    picked = [samples[i] for i in np.random.default_rng(0).choice(len(samples), VS_BATCH["tiny"], replace=False)]
    mesh = shd.make_mesh(config.mesh, jax.devices()[:1])
    optimizer = opt_lib.make_optimizer(config.train, 1000, config.model)
    runs = []
    for name, bk in (("today", config.data.length_buckets), ("chosen", buckets)):
        cfg = dataclasses.replace(config, data=dataclasses.replace(config.data, length_buckets=tuple(bk)))
        host = collate_rows(cfg, tokenizer, picked)
        state = step_lib.init_state(cfg, mesh, optimizer)
        runs.append({"name": name, "fn": step_lib.make_train_step(cfg, mesh, optimizer, 1000), "state": state,
                     "batch": shd.global_batch(mesh, step_lib.select_batch(host)), "times": [],
                     "length": host["input_ids"].shape[1]})
    for i in range(steps + 2):  # step 0: compile + the loss; step 1: warm-up
        for r in runs if i % 2 else runs[::-1]:
            t0 = time.perf_counter()
            r["state"], m = r["fn"](r["state"], r["batch"])
            jax.block_until_ready(r["state"])
            if i == 0:
                r["loss"] = float(m["loss"])
            elif i > 1:
                r["times"].append(time.perf_counter() - t0)
    rows = [{"buckets": r["name"], "row_length": r["length"], "p50_s": float(np.median(r["times"])),
             "loss_step1": r["loss"]} for r in runs]
    for r in rows:
        r["ratio"] = r["p50_s"] / rows[0]["p50_s"]
    _table(f"tiny step, the same {VS_BATCH['tiny']} windows at two row lengths ({steps} alternating steps)", rows,
           ["buckets", "row_length", "p50_s", "ratio", "loss_step1"])
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--memory", action="store_true")
    p.add_argument("--gpu-mfu", "--gpu-7b", dest="gpu_mfu", action="store_true",
                   help="7B width at --layers depth on the local accelerator (--gpu-7b: the name every bench shares)")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--seq-len", type=int, default=4096)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--layers", type=int, default=4, help="--gpu-mfu: LLM and tower depth")
    p.add_argument("--batch", type=int, default=1, help="--gpu-mfu: windows per step")
    p.add_argument("--vs-torch", action="store_true",
                   help="ours against transformers + torch AdamW (eager, torch.compile), same weights and batch")
    p.add_argument("--sizes", default="tiny,mid",
                   help="--vs-torch: tiny, mid (Qwen2-0.5B widths, 2+2 layers) and/or 7b (7B width, 2+2 layers, "
                        "bf16: a GPU's)")
    p.add_argument("--trajectories", default=None,
                   help="--vs-torch, --padding: a trajectory folder whose windows make the batches (default: "
                        "oracle trajectories collected as the quickstart does, into --case-dir/trajectories)")
    p.add_argument("--case-dir", default="runs/bench_vs_torch", help="--vs-torch: checkpoints and batches")
    p.add_argument("--cores", default=None, help="--vs-torch: CPU cores every worker is pinned to (default: all)")
    p.add_argument("--override", nargs="*", default=[], help="--vs-torch: config overrides (key=value)")
    p.add_argument("--ours-tree", nargs="*", default=[], metavar="NAME=PATH",
                   help="--vs-torch: also run ours from these source trees (e.g. a candidate's baseline commit, "
                        "`git archive COMMIT | tar -x -C PATH`)")
    p.add_argument("--tree", help=argparse.SUPPRESS)
    p.add_argument("--padding", action="store_true",
                   help="padding share of real windows with the length buckets (today's and the best ones)")
    p.add_argument("--draws", type=int, default=400, help="--padding: random batches per setting")
    p.add_argument("--worker", choices=("ours", "torch"), help=argparse.SUPPRESS)
    p.add_argument("--vs-size", help=argparse.SUPPRESS)
    p.add_argument("--case", help=argparse.SUPPRESS)
    p.add_argument("--json", default="bench_train.json")
    args = p.parse_args(argv)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, args.tree or here)
    if args.worker:
        os.sched_setaffinity(0, set(map(int, args.cores.split(","))))
        run_worker(args.worker, args.vs_size, args.batch, args.case, args.override)
        return 0
    if not (args.tiny or args.memory or args.gpu_mfu or args.vs_torch or args.padding):
        args.tiny = True
    if args.memory:
        _set_devices(8)
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    results = {}
    if args.vs_torch or args.padding:
        args.trajectories = args.trajectories or collect_trajectories(args.case_dir)
    if args.tiny:
        results["tiny"] = bench_tiny(args.steps)
    if args.memory:
        results["memory_7b"] = bench_memory(args.seq_len, args.frames)
    if args.gpu_mfu:
        results["gpu_mfu"] = bench_gpu_mfu(args.steps, args.layers, args.seq_len, args.frames, args.batch)
    if args.padding:
        results["padding"] = bench_padding(args.trajectories, args.draws)
        chosen = next(r for r in results["padding"] if r["size"] == "tiny" and r["buckets"].startswith("chosen"))
        buckets = tuple(int(b) for b in chosen["buckets"].split()[1].split(","))
        results["bucket_step"] = bench_bucket_step(args.trajectories, buckets, args.steps)
    if args.vs_torch:
        cores = set(map(int, args.cores.split(","))) if args.cores else os.sched_getaffinity(0)
        for size in args.sizes.split(","):
            trees = {"ours": here, **dict(t.split("=", 1) for t in args.ours_tree)}
            results[f"vs_torch_{size}"] = bench_vs_torch(size, VS_BATCH[size], args.steps, args.trajectories,
                                                         args.case_dir, cores, args.override, trees)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
