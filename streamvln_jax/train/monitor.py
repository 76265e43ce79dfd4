"""Training metrics: the FLOP count behind the MFU estimate, and the console / TensorBoard / jsonl / PNG logger.

FLOPs per step (model FLOPs, useful work only, dense matmuls; elementwise ops ignored):
  LLM:    6 * N_llm * tokens + 6 * L * H * hd * sum_rows(len^2)
          N_llm = matmul weights of the decoder layers + lm_head (the embedding gather is free); the attention
          term is QK^T and AV (2 * 2 * H * hd per query-key pair), halved for causality, times 3 for fwd+bwd.
  Vision: k * (N_vision + N_projector) * patches * frames + k * 2 * L_v * H_v * hd_v * patches^2 * frames
          over the real (unmasked) frames; k = 6 when the tower trains, 2 when it is frozen (nothing upstream
          of it needs gradients, so its backward is skipped).
tokens = real (attention-mask) tokens. Padding and masked frame slots are computed but not counted, so MFU is the
useful fraction. MFU = FLOPs / step time / (devices * peak FLOP/s of one device).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from streamvln_jax.config import Config

# Dense bf16 peak FLOP/s per device (vendor spec sheets, no sparsity).
PEAK_FLOPS = {
    "H100": 989e12, "H200": 989e12, "H800": 989e12, "A100": 312e12, "A800": 312e12, "L40S": 362e12,
    "RTX 4090": 165e12, "TPU v4": 275e12, "TPU v5 lite": 197e12, "TPU v5e": 197e12, "TPU v5p": 459e12,
    "TPU v5": 459e12, "TPU v6 lite": 918e12, "TPU v6e": 918e12,
}


def peak_flops(device_kind: str) -> float | None:
    """Peak bf16 FLOP/s of a device kind, longest matching name first; None when unknown (CPU)."""
    for name in sorted(PEAK_FLOPS, key=len, reverse=True):
        if name.lower() in device_kind.lower():
            return PEAK_FLOPS[name]
    return None


def llm_matmul_params(config: Config) -> int:
    c = config.model.llm
    d, f, h, kv, hd = c.hidden_size, c.intermediate_size, c.num_heads, c.num_kv_heads, c.head_dim
    per_layer = d * h * hd * 2 + d * kv * hd * 2 + 3 * d * f
    return c.num_layers * per_layer + d * c.vocab_size


def vision_matmul_params(config: Config) -> int:
    v = config.model.vision
    d = v.hidden_size
    tower = v.num_layers * (4 * d * d + 2 * d * v.intermediate_size) + v.patch_size**2 * 3 * d
    projector = d * config.model.llm.hidden_size + config.model.llm.hidden_size**2
    return tower + projector


def step_flops(config: Config, row_lengths: np.ndarray, real_frames: int, vision_trains: bool = True) -> float:
    """Model FLOPs of one train step (forward + backward) for rows of the given real lengths."""
    c, v = config.model.llm, config.model.vision
    row_lengths = np.asarray(row_lengths, np.float64)
    llm = 6.0 * llm_matmul_params(config) * row_lengths.sum()
    llm += 6.0 * c.num_layers * c.num_heads * c.head_dim * np.square(row_lengths).sum()
    k = 6.0 if vision_trains else 2.0
    patches = v.num_patches
    vision = k * vision_matmul_params(config) * patches * real_frames
    vision += k * 2.0 * v.num_layers * v.hidden_size * patches**2 * real_frames
    return float(llm + vision)


def batch_flops(config: Config, host_batch: dict, vision_trains: bool = True) -> float:
    lengths = np.asarray(host_batch["attention_mask"]).sum(axis=1)
    frames = int(np.asarray(host_batch["frame_mask"]).sum())
    return step_flops(config, lengths, frames, vision_trains)


# Per-source sums of a mixture step (train/step.py source_metrics), float [num_sources] each.
SOURCE_SUMS = ("source_loss_sum", "source_weight", "source_tokens", "source_samples")


def source_names(config: Config) -> tuple[str, ...]:
    """The mixture's source names when it has several (batch["source"] indexes them); () otherwise."""
    names = tuple(s.name for s in config.mixture.sources)
    return names if len(names) > 1 else ()


def per_source(names: tuple[str, ...], sums: dict) -> dict:
    """loss/<name>, supervised_tokens/<name> (loss weights), tokens/<name>, samples/<name> of the sources present
    in the step; the step's loss is the supervised-token-weighted mean of the sources' losses."""
    out = {}
    for k, name in enumerate(names):
        if sums["source_samples"][k] > 0:
            out[f"loss/{name}"] = float(sums["source_loss_sum"][k] / max(sums["source_weight"][k], 1.0))
            out[f"supervised_tokens/{name}"] = float(sums["source_weight"][k])
            out[f"tokens/{name}"] = float(sums["source_tokens"][k])
            out[f"samples/{name}"] = float(sums["source_samples"][k])
    return out


class MetricsLogger:
    """tqdm bar + TensorBoard events + metrics.jsonl while training; a PNG loss curve at the end.
    Only the primary process writes (enabled=False elsewhere)."""

    def __init__(self, out_dir: str | os.PathLike, total_steps: int, start_step: int = 0, enabled: bool = True,
                 progress: bool = True):
        self.out_dir = Path(out_dir)
        self.enabled = enabled
        self.bar = self.writer = self.jsonl = None
        if not enabled:
            return
        from tensorboardX import SummaryWriter
        from tqdm.auto import tqdm

        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(str(self.out_dir / "tb"))
        self.jsonl = open(self.out_dir / "metrics.jsonl", "a")
        self.bar = tqdm(total=total_steps, initial=start_step, desc="train", unit="step", disable=not progress,
                        dynamic_ncols=True)

    def log(self, step: int, metrics: dict, show: bool = True) -> None:
        """metrics: floats (or strings, kept out of TensorBoard) of the update that produced `step`."""
        if not self.enabled:
            return
        record = {"step": step, **metrics}
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        for key, value in metrics.items():  # "time" is an event's own wall time in TensorBoard
            if isinstance(value, (int, float)) and np.isfinite(value) and key != "time":
                self.writer.add_scalar(f"train/{key}", value, step)
        self.bar.update(step - self.bar.n)
        if show:
            keys = ("loss", "lr", "grad_norm", "tokens_per_s", "mfu", *(k for k in metrics if k.startswith("loss/")))
            self.bar.set_postfix({k: f"{metrics[k]:.4g}" for k in keys if isinstance(metrics.get(k), float)})

    def event(self, step: int, name: str, detail) -> None:
        """A record that is not a step's metrics ({"step", "event", name: detail}; read_metrics skips it)."""
        if self.enabled:
            self.jsonl.write(json.dumps({"step": step, "event": name, name: detail}) + "\n")
            self.jsonl.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        self.bar.close()
        self.writer.close()
        self.jsonl.close()
        plot_loss_curve(self.out_dir / "metrics.jsonl", self.out_dir / "loss.png")


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The step records of metrics.jsonl (not the events); a resumed run appends, so the last record of a step
    wins."""
    by_step: dict[int, dict] = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                record = json.loads(line)
                if "event" not in record:
                    by_step[record["step"]] = record
    return [by_step[s] for s in sorted(by_step)]


def plot_loss_curve(jsonl: str | os.PathLike, png: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(jsonl)
    if not records:
        return
    steps = [r["step"] for r in records]
    fig, (ax_loss, ax_lr) = plt.subplots(2, 1, figsize=(7, 5), sharex=True, height_ratios=(3, 1))
    ax_loss.plot(steps, [r["loss"] for r in records], lw=1)
    ax_loss.set_ylabel("loss (token mean)")
    ax_loss.grid(alpha=0.3)
    ax_lr.plot(steps, [r["lr"] for r in records], lw=1, color="tab:orange")
    ax_lr.set_ylabel("LLM lr")
    ax_lr.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
