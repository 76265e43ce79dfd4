"""Policy server overhead and batching on this machine (tiny random model, loopback).

    python tools/bench_serve.py --steps 20 --out bench_serve.json

Rows: in-process `act` (baseline, measured in the same run) at 1 and 16 rows; the server at 1 and 16 concurrent
sessions (latency p50/p99 seen by the client, overhead = server p50 / in-process p50); throughput at 16 sessions
with the batching window on (5 ms) and off (0: one model call per message).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))


def in_process(agent, rows_active: int, steps: int, frames) -> np.ndarray:
    state = agent.initial_state()
    for row in range(rows_active):
        state = agent.reset_row(state, row, f"walk to door {row}")
    rows = np.arange(agent.batch_size) < rows_active
    times = []
    for t in range(steps):
        rgb = np.zeros((agent.batch_size, *frames.shape[1:]), np.uint8)
        rgb[:rows_active] = frames[t % len(frames)]
        started = time.perf_counter()
        state, _ = agent.act(state, rgb, rows=rows)
        times.append(time.perf_counter() - started)
    return np.asarray(times)


def through_server(agent, sessions: int, steps: int, frames, window_ms: float):
    from streamvln_jax.client import PolicyClient
    from streamvln_jax.serve.server import BackgroundServer, PolicyServer

    latencies, errors = [], []
    with BackgroundServer(PolicyServer(agent, "tiny", batch_window_ms=window_ms)) as server:
        def session(index):
            try:
                with PolicyClient(server.url, timeout=600) as client:
                    client.open(f"walk to door {index}", image_size=frames.shape[1:3])
                    for t in range(steps):
                        started = time.perf_counter()
                        client.step(frames[t % len(frames)])
                        latencies.append(time.perf_counter() - started)
            except Exception as err:  # counted as a lost session
                errors.append(err)

        threads = [threading.Thread(target=session, args=(i,)) for i in range(sessions)]
        started = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - started
        stats = dict(server.server.stats)
    return np.asarray(latencies), elapsed, stats, len(errors)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=20, help="steps per session (default 20)")
    parser.add_argument("--sessions", type=int, default=16, help="sessions of the multi-session rows (default 16)")
    parser.add_argument("--out", default="bench_serve.json", help="JSON output")
    args = parser.parse_args()

    from streamvln_jax.config import load_config
    from streamvln_jax.serve.cli import load_agent, warm_up
    from streamvln_jax.testing import write_tiny_checkpoint

    config = load_config("configs/tiny.yaml")
    checkpoint = write_tiny_checkpoint(tempfile.mkdtemp(), config.model, never_stop=True)
    agent = load_agent(checkpoint, "configs/tiny.yaml", [], args.sessions)
    warm_up(agent)
    size = config.model.vision.image_size
    frames = np.random.default_rng(0).integers(0, 256, (8, size, size, 3), dtype=np.uint8)
    rows = []

    def add(name, sessions, latencies, elapsed, stats=None, lost=0, baseline=None):
        p50, p99 = (float(v) for v in np.percentile(latencies * 1e3, [50, 99]))
        rows.append({"case": name, "sessions": sessions, "p50_ms": p50, "p99_ms": p99,
                     "steps_per_s": len(latencies) / elapsed,
                     "overhead_p50": p50 / baseline if baseline else 1.0, "lost_sessions": lost,
                     "batches": (stats or {}).get("batches")})
        return p50

    base = {}
    for n in (1, args.sessions):
        times = in_process(agent, n, args.steps, frames)
        base[n] = add(f"in-process act ({n} rows)", n, times, times.sum() / n)
    for n in (1, args.sessions):
        latencies, elapsed, stats, lost = through_server(agent, n, args.steps, frames, 5.0)
        add("server, window 5 ms", n, latencies, elapsed, stats, lost, base[n])
    latencies, elapsed, stats, lost = through_server(agent, args.sessions, args.steps, frames, 0.0)
    add("server, window 0 (no batching)", args.sessions, latencies, elapsed, stats, lost, base[args.sessions])

    print(f"{'case':34s} {'sess':>4s} {'p50 ms':>8s} {'p99 ms':>8s} {'steps/s':>8s} {'p50/base':>8s} "
          f"{'batches':>7s} {'lost':>4s}")
    for r in rows:
        print(f"{r['case']:34s} {r['sessions']:4d} {r['p50_ms']:8.1f} {r['p99_ms']:8.1f} {r['steps_per_s']:8.1f} "
              f"{r['overhead_p50']:8.2f} {str(r['batches']):>7s} {r['lost_sessions']:4d}")
    on = next(r for r in rows if r["case"].startswith("server, window 5") and r["sessions"] == args.sessions)
    off = rows[-1]
    print(f"batching on / off throughput: {on['steps_per_s'] / off['steps_per_s']:.2f}x")
    with open(args.out, "w") as f:
        json.dump({"rows": rows, "steps": args.steps, "batching_speedup": on["steps_per_s"] / off["steps_per_s"]},
                  f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
