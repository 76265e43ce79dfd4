"""The official approach's train step in PyTorch, for `tools/bench_train.py --vs-torch` and its equal-work test.

transformers' LlavaOnevision model (loaded from a PyTorch checkpoint folder) on our batch format: the real frames
through its video path (`get_video_features`: SigLIP, projector, 2x2 bilinear pooling; the one newline it appends
per video is dropped, StreamVLN has none), spliced into the token embeddings at the placeholder slots, Qwen2 with
the padding mask and positions, full logits and transformers' own causal-LM loss (the mean token CE over the
labels != -100), then backward, gradient clipping and torch.optim.AdamW with one parameter group per part and
rate, as the official training does (docs/streamvln_facts.md, "Training hyper-parameters"). Needs torch; import
this module lazily.
"""

from __future__ import annotations

import numpy as np
import torch

from streamvln_jax.config import ModelConfig, TrainConfig
from streamvln_jax.convert.mapping import VISION_PREFIX, params_from_state_dict, to_llava_name
from streamvln_jax.model.llava import normalize_pixels
from streamvln_jax.text.dialogue import IGNORE_INDEX
from streamvln_jax.train import optimizer as opt_lib

STATE_DICT_LAYOUT = "hf5_state_dict"  # the names of model.state_dict() under the installed transformers (5)


def load_model(folder, device: str = "cpu"):
    """LlavaOnevisionForConditionalGeneration.from_pretrained(folder) in float32 (the master weights), train mode
    (no dropout in it), on `device`."""
    from transformers import LlavaOnevisionForConditionalGeneration

    model = LlavaOnevisionForConditionalGeneration.from_pretrained(folder, dtype=torch.float32)
    return model.to(device).train()


def part_of(torch_name: str) -> str:
    """Our top-level params part (vision, projector, llm) of a state-dict name."""
    llava = to_llava_name(torch_name, STATE_DICT_LAYOUT)
    if llava.startswith(VISION_PREFIX):
        return "vision"
    return "projector" if llava.startswith("model.mm_projector.") else "llm"


def _decays(torch_name: str) -> bool:
    # HF Trainer: no weight decay on biases and norm weights (as optimizer.decay_mask).
    return not (torch_name.endswith("bias") or "norm" in torch_name)


class TorchTrainStep:
    """model + AdamW + the schedule; `step(batch)` runs one update and returns the loss (a float).
    compute_dtype "bfloat16": the forward under torch.autocast (float32 master weights, as mixed-precision
    training keeps them)."""

    def __init__(self, model, train_cfg: TrainConfig, total_steps: int, compile: bool = False,
                 compute_dtype: str = "float32"):
        self.model = model
        self.autocast = compute_dtype == "bfloat16"
        self.train_cfg = train_cfg
        trainable = set(opt_lib.trainable_parts(train_cfg))
        rates = opt_lib.part_learning_rates(train_cfg)
        groups: dict[tuple[str, bool], list] = {}
        for name, p in model.named_parameters():
            part = part_of(name)
            p.requires_grad_(part in trainable)
            if part in trainable:
                groups.setdefault((part, _decays(name)), []).append(p)
        self.params = [p for ps in groups.values() for p in ps]
        self.optimizer = torch.optim.AdamW(
            [{"params": ps, "lr": rates[part], "weight_decay": train_cfg.weight_decay if decay else 0.0}
             for (part, decay), ps in groups.items()],
            betas=(train_cfg.b1, train_cfg.b2), eps=train_cfg.eps)
        multiplier = opt_lib.lr_lambda(train_cfg, total_steps)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: float(multiplier(step)))
        self.loss_fn = torch.compile(self.loss) if compile else self.loss

    def loss(self, input_ids, labels, attention_mask, positions, visual_index, pixels, row_offsets):
        m = self.model
        video = m.model.get_video_features(pixel_values_videos=pixels, vision_feature_layer=-1,
                                           vision_feature_select_strategy="full", output_hidden_states=True)
        visual = video.pooler_output[0, :-1]  # [real frames * tokens_per_frame, D]; drop the video's newline
        embeds = m.model.get_input_embeddings()(input_ids.clamp(min=0))
        slots = visual_index >= 0
        gathered = visual[(visual_index + row_offsets[:, None]).clamp(min=0)]
        embeds = torch.where(slots[..., None], gathered, embeds)
        hidden = m.model.language_model(inputs_embeds=embeds, attention_mask=attention_mask,
                                        position_ids=positions).last_hidden_state
        logits = m.lm_head(hidden)
        return m.loss_function(logits, labels, m.config.text_config.vocab_size)

    def step(self, inputs: dict) -> float:
        device = next(self.model.parameters()).device.type
        with torch.autocast(device, dtype=torch.bfloat16, enabled=self.autocast):
            loss = self.loss_fn(**inputs)
        loss.backward()
        if self.train_cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.params, self.train_cfg.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        return float(loss.detach())


def torch_inputs(batch: dict, tokens_per_frame: int, device: str = "cpu") -> dict:
    """Our numpy batch -> the tensors `TorchTrainStep.loss` takes. The real frames (a prefix of each row's slots)
    become one video; row_offsets[b] is where row b's visual tokens start in it."""
    real = batch["frame_mask"]
    frames = batch["frames"][real]  # [real frames, S, S, 3], row-major
    pixels = torch.from_numpy(normalize_pixels(frames)).permute(0, 3, 1, 2)[None]
    offsets = np.concatenate([[0], np.cumsum(real.sum(1))[:-1]]) * tokens_per_frame
    labels = np.where(batch["attention_mask"], batch["labels"], IGNORE_INDEX)
    ints = {"input_ids": batch["input_ids"], "labels": labels, "attention_mask": batch["attention_mask"],
            "positions": batch["positions"], "visual_index": batch["visual_index"], "row_offsets": offsets}
    out = {k: torch.from_numpy(np.asarray(v).astype(np.int64)) for k, v in ints.items()}
    out["pixels"] = pixels.contiguous()
    return {k: v.to(device) for k, v in out.items()}


def our_params(model_cfg: ModelConfig, model) -> dict:
    """The torch model's weights as our params tree (float32 numpy), through the converter's mapping."""
    state = {k: v.detach().float().cpu().numpy() for k, v in model.state_dict().items()}
    return params_from_state_dict(model_cfg, state, STATE_DICT_LAYOUT)
