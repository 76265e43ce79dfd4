"""Train-step benchmark. Three modes, each prints a table (ratios against a baseline of the same run) and writes JSON.

  python tools/bench_train.py --tiny          step time / tokens/s of the tiny config on this machine
                                              (baseline remat=none; remat=full; grad_accum=2)
  python tools/bench_train.py --memory        per-device memory of the 7B train step, 8 fake CPU devices, FSDP,
                                              from AOT compiles on abstract inputs, remat none vs full
  python tools/bench_train.py --gpu-mfu       reduced-depth model at 7B width, bf16, on the local accelerator
                                              (also --gpu-7b; tools/gpu_check.sh runs it):
                                              step time, tokens/s, MFU (keep it under ~3 minutes)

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
    p.add_argument("--json", default="bench_train.json")
    args = p.parse_args(argv)
    if not (args.tiny or args.memory or args.gpu_mfu):
        args.tiny = True
    if args.memory:
        _set_devices(8)
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    results = {}
    if args.tiny:
        results["tiny"] = bench_tiny(args.steps)
    if args.memory:
        results["memory_7b"] = bench_memory(args.seq_len, args.frames)
    if args.gpu_mfu:
        results["gpu_mfu"] = bench_gpu_mfu(args.steps, args.layers, args.seq_len, args.frames, args.batch)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
