"""PyTorch reference modules (transformers' SigLIP and Qwen2, the LLaVA projector and pooling).

Used by `streamvln-jax parity` and by the tests. Needs torch (the `[test]` extra); import this module lazily.
`Reference(cfg, seed)` builds random modules; `Reference.from_state_dict(cfg, tensors)` loads weights given in the
LLaVA / StreamVLN layout (docs/streamvln_facts.md, "Checkpoint layouts"); `state_dict()` returns them in that layout.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from transformers import Qwen2Config, Qwen2ForCausalLM, SiglipVisionConfig, SiglipVisionModel

from streamvln_jax.config import ModelConfig
from streamvln_jax.convert.mapping import VISION_PREFIX

_UNUSED_VISION = "post_layernorm"
_PROJECTOR = {"model.mm_projector.0.": 0, "model.mm_projector.2.": 2}


def _vision_llava_name(torch_key: str) -> str:
    # transformers 5 names SiglipVisionModel's keys without the `vision_model.` module prefix; 4.x keeps it.
    return VISION_PREFIX + torch_key.removeprefix("vision_model.")


class Reference:
    def __init__(self, cfg: ModelConfig, seed: int = 0):
        torch.manual_seed(seed)
        v, c = cfg.vision, cfg.llm
        self.cfg = cfg
        self.vision = SiglipVisionModel(SiglipVisionConfig(
            hidden_size=v.hidden_size, intermediate_size=v.intermediate_size, num_hidden_layers=v.num_layers,
            num_attention_heads=v.num_heads, patch_size=v.patch_size, image_size=v.image_size,
            hidden_act="gelu_pytorch_tanh", layer_norm_eps=v.layer_norm_eps, attention_dropout=0.0,
            vision_use_head=False, attn_implementation="eager")).eval()
        self.projector = torch.nn.Sequential(
            torch.nn.Linear(v.hidden_size, c.hidden_size), torch.nn.GELU(), torch.nn.Linear(c.hidden_size, c.hidden_size))
        self.llm = Qwen2ForCausalLM(Qwen2Config(
            hidden_size=c.hidden_size, intermediate_size=c.intermediate_size, num_hidden_layers=c.num_layers,
            num_attention_heads=c.num_heads, num_key_value_heads=c.num_kv_heads, vocab_size=c.vocab_size,
            rope_theta=c.rope_theta, rms_norm_eps=c.rms_norm_eps, max_position_embeddings=c.max_position_embeddings,
            tie_word_embeddings=False, use_sliding_window=False, attn_implementation="eager",
            head_dim=c.head_dim)).eval()
        # Random (non-trivial) norms and biases, so parity covers them too.
        with torch.no_grad():
            for name, p in list(self.vision.named_parameters()) + list(self.llm.named_parameters()):
                if "norm" in name or name.endswith("bias"):
                    p.add_(0.1 * torch.randn_like(p))

    @classmethod
    def from_state_dict(cls, cfg: ModelConfig, tensors: dict[str, np.ndarray]) -> "Reference":
        """Modules of `cfg` holding `tensors` (LLaVA-layout names, torch shapes). Every module weight must be
        present (strict); extra names are ignored. Weights are loaded as float32."""
        ref = cls(cfg)
        ref.load_llava_state_dict(tensors)
        return ref

    def load_llava_state_dict(self, tensors: dict[str, np.ndarray]) -> None:
        def pick(name: str) -> torch.Tensor:
            if name not in tensors:
                raise KeyError(f"reference weights: tensor {name} is missing")
            return torch.from_numpy(np.asarray(tensors[name], np.float32).copy())

        vision = {k: pick(_vision_llava_name(k)) for k in self.vision.state_dict()
                  if not (_UNUSED_VISION in k and _vision_llava_name(k) not in tensors)}
        # strict but for post_layernorm, never used (docs/streamvln_facts.md, "Vision tower")
        self.vision.load_state_dict(vision, strict=False)
        missing = set(self.vision.state_dict()) - set(vision)
        assert all(_UNUSED_VISION in k for k in missing), missing
        self.projector.load_state_dict(
            {f"{i}.{part}": pick(f"{prefix}{part}") for prefix, i in _PROJECTOR.items() for part in ("weight", "bias")},
            strict=True)
        self.llm.load_state_dict({k: pick(k) for k in self.llm.state_dict()}, strict=True)

    def state_dict(self) -> dict[str, np.ndarray]:
        out = {}
        for k, t in self.vision.state_dict().items():
            out[_vision_llava_name(k)] = t.detach().float().numpy()
        for prefix, i in _PROJECTOR.items():
            out[prefix + "weight"] = self.projector[i].weight.detach().numpy()
            out[prefix + "bias"] = self.projector[i].bias.detach().numpy()
        for k, t in self.llm.state_dict().items():
            out[k] = t.detach().float().numpy()
        return out

    @torch.no_grad()
    def vision_hidden(self, pixels_nhwc: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(pixels_nhwc).permute(0, 3, 1, 2).float()
        out = self.vision(pixel_values=x, output_hidden_states=True)
        # last layer, before post_layernorm (docs/streamvln_facts.md, "Vision tower")
        return out.hidden_states[-1].numpy()

    @torch.no_grad()
    def encode_frames(self, pixels_nhwc: np.ndarray) -> np.ndarray:
        feats = torch.from_numpy(self.vision_hidden(pixels_nhwc))
        proj = self.projector(feats)
        n, p, c = proj.shape
        g = int(math.isqrt(p))
        x = proj.view(n, g, g, c).permute(0, 3, 1, 2)
        out = math.ceil(g / 2)
        # align_corners False, no antialias (docs/streamvln_facts.md, "Projector and pooling")
        x = F.interpolate(x, size=[out, out], mode="bilinear")
        return x.permute(0, 2, 3, 1).reshape(n, out * out, c).numpy()

    @torch.no_grad()
    def logits(self, embeds: np.ndarray, attention_mask: np.ndarray | None = None) -> np.ndarray:
        kwargs = {}
        if attention_mask is not None:
            kwargs["attention_mask"] = torch.from_numpy(attention_mask.astype(np.int64))
        return self.llm(inputs_embeds=torch.from_numpy(embeds).float(), **kwargs).logits.float().numpy()

    @torch.no_grad()
    def embed(self, ids: np.ndarray) -> np.ndarray:
        return self.llm.model.embed_tokens(torch.from_numpy(ids.astype(np.int64))).numpy()


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def agent_turns(agent, instruction: str, frames) -> tuple[list, list]:
    """Our StreamingAgent at successive turns, one uint8 frame [H, W, 3] each, stopping after a STOP:
    [(preprocessed frame, phrase index, actions)], and the greedy actions in order."""
    state = agent.reset([instruction])
    out = []
    for frame in frames:
        rgb = np.asarray(frame)[None]
        turn = agent.turn(state, rgb)
        state = turn.state
        acts = [a for a in turn.actions[0].tolist() if a >= 0]
        out.append((agent.preprocess(rgb)[0], int(turn.phrase[0]), acts))
        if 0 in acts:
            break
    return out, [a for _, _, acts in out for a in acts]


def transformers_turn_actions(model, tokenizer, instruction: str, turns: list) -> list[int]:
    """The greedy action of transformers' LlavaOnevision `model` at every decision of `turns` (agent_turns), given
    the same dialogue (train prompt style, one window) with its own embeddings and its own visual tokens of the
    same frames: teacher-forced on our actions, one forward over the whole dialogue."""
    from streamvln_jax.text import dialogue
    from streamvln_jax.text.tokenizer import action_token_ids, special_ids

    ids, action_ids = special_ids(tokenizer), action_token_ids(tokenizer)
    pieces, decisions = [], []  # embeddings (torch [n, D]) in order; positions whose logits choose an action

    def add(tid, frame):
        if tid == dialogue.IMAGE_PLACEHOLDER:
            pixels = torch.from_numpy((frame.astype(np.float32) / 255.0 - 0.5) / 0.5).permute(2, 0, 1)
            visual = model.model.get_video_features(pixels[None, None], vision_feature_layer=-1,
                                                    vision_feature_select_strategy="full").pooler_output
            pieces.append(visual[0, :-1])  # transformers appends an image_newline; StreamVLN does not
        else:
            pieces.append(model.get_input_embeddings()(torch.tensor([tid])))

    with torch.no_grad():
        for k, (frame, phrase, acts) in enumerate(turns):
            prompt = (dialogue.encode_window_start(tokenizer, instruction, False, phrase) if k == 0
                      else [ids.im_end, ids.newline] + dialogue.encode_turn_prompt(tokenizer, phrase))
            for tid in prompt:
                add(tid, frame)
            for a in acts:
                decisions.append(sum(len(p) for p in pieces) - 1)
                add(action_ids[a], frame)
        logits = model(inputs_embeds=torch.cat(pieces)[None]).logits[0].numpy()
    return logits[decisions][:, list(action_ids)].argmax(-1).tolist()
