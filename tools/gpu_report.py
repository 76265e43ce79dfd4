"""Merge the step JSONs of tools/gpu_check.sh into one JSON and one markdown table.

    python tools/gpu_report.py runs/gpu_check    # reads agent, model, train, eval, aot .json and *.status.json

Rows of a step that failed or timed out say so (with its log file) instead of a number; nothing is filled in.
Goals reported against: 7B turn latency at batch 1 <= 45 ms on one H100, training MFU >= 50%.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

WINDOW_TURNS = 8  # bench_agent times 3 windows from a fresh reset: turns 0, 8, 16 are window starts
LATENCY_GOAL_MS = 45.0
MFU_GOAL = 0.5


def load(out: Path, name: str):
    path = out / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def status(out: Path, name: str) -> str:
    path = out / f"{name}.status.json"
    if not path.exists():
        return "not run"
    s = json.loads(path.read_text())
    if s["rc"] == 0:
        return "ok"
    why = "timed out" if s["rc"] in (124, 137) else f"failed (rc {s['rc']})"
    return f"{why} after {s['seconds']} s, see {name}.log"


def agent_rows(res: dict) -> list[tuple[str, str, str]]:
    b1 = res["batch1"]
    ms = np.asarray(b1["turn_ms"])
    starts = ms[np.arange(len(ms)) % WINDOW_TURNS == 0]
    later = ms[np.arange(len(ms)) % WINDOW_TURNS != 0]
    goal = "met" if b1["p50_ms"] <= LATENCY_GOAL_MS else "not met"
    rows = [("agent turn, batch 1, p50 / p90", f"{b1['p50_ms']:.1f} / {b1['p90_ms']:.1f} ms",
             f"goal <= {LATENCY_GOAL_MS:.0f} ms: {goal}; paper: ~270 ms on an RTX 4090"),
            ("agent window-start turn, batch 1, p50", f"{np.percentile(starts, 50):.1f} ms",
             f"{len(starts)} turns (prefill of instruction + memory + frame, then decode)"),
            ("agent later turn, batch 1, p50", f"{np.percentile(later, 50):.1f} ms", f"{len(later)} turns")]
    big = [k for k in res if k.startswith("batch") and k != "batch1"]
    for key in big:
        x = res[key]
        rows.append((f"agent turns/s, {key.replace('batch', 'batch ')}", f"{x['turns_per_s']:.1f}",
                     f"p50 {x['p50_ms']:.0f} ms per batched turn"))
    return rows


def model_rows(res: dict) -> list[tuple[str, str, str]]:
    rows = []
    for key, r in res.get("prefill", {}).items():
        value = r["error"] if "error" in r else f"{r['ms']:.1f} ms"
        rows.append((f"model prefill {key.replace('_', ' ')}", value, "" if "error" in r else
                     f"{r['tokens_per_s']:.0f} tokens/s"))
    for key, r in res.get("decode", {}).items():
        value = r["error"] if "error" in r else f"{r['ms_per_step']:.2f} ms/step"
        rows.append((f"model decode {key}, context {res['context']}/{res['capacity']}", value,
                     "" if "error" in r else f"HBM utilisation {r['hbm_utilisation']:.0%}"))
    return rows


def train_rows(res: dict) -> list[tuple[str, str, str]]:
    rows = []
    for r in res.get("gpu_mfu", []):
        if r.get("note"):
            rows.append((f"train step, remat={r['remat']}", r["note"], ""))
            continue
        goal = "met" if r["mfu"] >= MFU_GOAL else "not met"
        rows.append((f"train step, remat={r['remat']} (7B width, 4+4 layers)",
                     f"{r['step_s'] * 1e3:.0f} ms, MFU {r['mfu']:.0%}",
                     f"{r['tokens_per_s']:.0f} tokens/s, {r['tflops']:.0f} TFLOP/s; goal MFU >= 50%: {goal}"))
    return rows


def eval_rows(res: dict) -> list[tuple[str, str, str]]:
    rows = []
    for r in res["rows"]:
        if r["runner"].startswith("official"):
            continue
        rows.append((f"rollout episodes/h, {r['runner']}, batch {r['batch']}", f"{r['episodes_per_hour']:.0f}",
                     f"{res['max_steps']}-step episodes; {r['ratio']:.1f}x the paper's one episode per GPU"))
    return rows


def aot_rows(res: dict) -> list[tuple[str, str, str]]:
    return [(f"AOT {r['name']}, batch {r['batch']}, {res['dtype']}", f"temp {r['temp'] / 1e9:.2f} GB",
             f"cache {r['cache'] / 1e9:.2f} GB, temp/cache {r['temp_over_cache']:.2f}") for r in res["rows"]]


def main(argv=None) -> int:
    out = Path((argv or sys.argv[1:] or ["runs/gpu_check"])[0])
    makers = {"agent": agent_rows, "model": model_rows, "train": train_rows, "eval": eval_rows, "aot": aot_rows}
    report = {"steps": {}, "rows": []}
    device = None
    for name, make in makers.items():
        res, st = load(out, name), status(out, name)
        report["steps"][name] = {"status": st, "result": res}
        if res is not None and st == "ok":
            device = device or res.get("device")
            report["rows"] += [{"step": name, "what": w, "value": v, "note": n} for w, v, n in make(res)]
        else:
            report["rows"].append({"step": name, "what": name, "value": st, "note": ""})
    report["device"] = device
    (out / "gpu_check.json").write_text(json.dumps(report, indent=1))
    lines = [f"Device: {device or 'unknown (no step finished)'}", "", "| step | measurement | value | note |",
             "|---|---|---|---|"]
    lines += [f"| {r['step']} | {r['what']} | {r['value']} | {r['note']} |" for r in report["rows"]]
    (out / "gpu_check.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
