"""Write the checkpoint-layout fixtures of an installed transformers 4.x (tests/data/transformers_<version>/).

transformers 5 cannot write the layouts transformers 4 writes, so tests read these tiny files instead. Run with
an older transformers on the path, for example:

    pip install --target /tmp/tf457 --no-deps transformers==4.57.1 huggingface_hub==0.36.0 tokenizers==0.22.1
    PYTHONPATH=/tmp/tf457 python tools/make_layout_fixtures.py
    pip install --target /tmp/tf445 --no-deps transformers==4.45.2 huggingface_hub==0.25.2 tokenizers==0.20.3

It writes, for one tiny LlavaOnevisionForConditionalGeneration with odd dims and random weights (bfloat16):
`save_pretrained/` (model.save_pretrained) and, where its names differ from those, `state_dict/`
(safetensors.torch.save_file(model.state_dict()) plus model.config.save_pretrained). Imports nothing from
streamvln_jax. Written so far: 4.57.1 (both folders) and 4.45.2 (the version StreamVLN used; only
save_pretrained/, its state_dict has the same names).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import transformers
from safetensors import safe_open
from safetensors.torch import save_file
from transformers import LlavaOnevisionConfig, LlavaOnevisionForConditionalGeneration

ROOT = Path(__file__).resolve().parents[1] / "tests" / "data"


def tiny_model(seed: int = 0) -> LlavaOnevisionForConditionalGeneration:
    """Odd dims: SigLIP width 20 (4 heads of 5), 35 px / 7 px patches (5x5 grid); Qwen2 width 24 (3 heads of 8,
    1 kv head), vocabulary 301. Norms and biases are randomised too, so a test sees them."""
    torch.manual_seed(seed)
    vision = dict(model_type="siglip_vision_model", hidden_size=20, intermediate_size=36, num_hidden_layers=3,
                  num_attention_heads=4, patch_size=7, image_size=35, vision_use_head=False)
    text = dict(model_type="qwen2", hidden_size=24, intermediate_size=44, num_hidden_layers=2, num_attention_heads=3,
                num_key_value_heads=1, head_dim=8, vocab_size=301, rope_theta=1_000_000.0, rms_norm_eps=1e-6,
                tie_word_embeddings=False, use_sliding_window=False, max_position_embeddings=4096)
    config = LlavaOnevisionConfig(vision_config=vision, text_config=text, vision_feature_layer=-1,
                                  vision_feature_select_strategy="full", image_token_index=299, video_token_index=300,
                                  tie_word_embeddings=False)
    model = LlavaOnevisionForConditionalGeneration(config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name or name.endswith("bias") or "newline" in name:
                p.add_(0.1 * torch.randn_like(p))
    return model.to(torch.bfloat16)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / f"transformers_{transformers.__version__}")
    args = parser.parse_args()
    model = tiny_model()
    model.save_pretrained(args.out / "save_pretrained")
    with safe_open(str(args.out / "save_pretrained" / "model.safetensors"), "pt") as f:
        saved_names = set(f.keys())
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    if set(state) != saved_names:  # transformers >= 4.52 renames on save; before, both are the same layout
        (args.out / "state_dict").mkdir(parents=True, exist_ok=True)
        save_file(state, str(args.out / "state_dict" / "model.safetensors"), metadata={"format": "pt"})
        model.config.save_pretrained(args.out / "state_dict")
    print(f"wrote {args.out} with transformers {transformers.__version__}")


if __name__ == "__main__":
    main()
