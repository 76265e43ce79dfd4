"""An `onevision` export loaded by an older transformers (StreamVLN used 4.45.2): same logits as our model.

    pip install --target /tmp/tf445 --no-deps transformers==4.45.2 tokenizers==0.20.3 huggingface_hub==0.25.2
    python tools/check_export_transformers4.py --transformers /tmp/tf445

Writes a tiny checkpoint with a non-default rope_theta (1e6, as the 7B; a loader that misses it falls back to
Qwen2's 10000), exports it with `--layout onevision` (this environment's transformers writes the config), then
in a child process with only that transformers on sys.path loads the folder with
`LlavaOnevisionForConditionalGeneration.from_pretrained` and runs its vision tower + projector and its forward
on the same inputs as our model. Prints the relative errors and exits 1 past 1e-4 (float32).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TOL = 1e-4
CHILD = """
import sys, numpy as np, torch, transformers
from transformers import LlavaOnevisionForConditionalGeneration
folder, inputs = sys.argv[1], np.load(sys.argv[2])
model, info = LlavaOnevisionForConditionalGeneration.from_pretrained(folder, torch_dtype=torch.float32,
                                                                     output_loading_info=True)
missing = [k for k in info["missing_keys"]]
with torch.no_grad():
    pixels = torch.from_numpy(inputs["pixels"]).permute(0, 3, 1, 2)
    tower = model.vision_tower(pixels, output_hidden_states=True).hidden_states[-1]
    projected = model.multi_modal_projector(tower).numpy()
    logits = model(inputs_embeds=torch.from_numpy(inputs["embeds"])).logits.numpy()
np.savez(sys.argv[3], projected=projected, logits=logits, version=transformers.__version__,
         missing=np.array(missing + info["unexpected_keys"], dtype=object), rope=model.config.text_config.rope_theta)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transformers", required=True, help="folder holding the older transformers (pip --target)")
    args = parser.parse_args()
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    from streamvln_jax import model as M
    from streamvln_jax.convert.export import export
    from streamvln_jax.convert.reference import rel_err
    from streamvln_jax.model.projector import project
    from streamvln_jax.model.siglip import vision_tower
    from streamvln_jax.testing import ONE_LAYER, tiny_config, write_tiny_checkpoint

    work = Path(tempfile.mkdtemp(prefix="export_tf4_"))
    cfg = tiny_config(*ONE_LAYER, "model.llm.rope_theta=1000000.0").model
    write_tiny_checkpoint(str(work / "ckpt"), cfg)
    export(work / "ckpt", work / "onevision", "onevision", progress=False)
    cfg, params = M.load_pretrained(work / "ckpt")
    rng = np.random.default_rng(0)
    pixels = rng.uniform(-1, 1, (2, cfg.vision.image_size, cfg.vision.image_size, 3)).astype(np.float32)
    embeds = np.asarray(M.embed_tokens(cfg, params, rng.integers(0, cfg.llm.vocab_size, (1, 300)).astype(np.int32)))
    np.savez(work / "inputs.npz", pixels=pixels, embeds=embeds)
    env = {**os.environ, "PYTHONPATH": args.transformers}
    subprocess.run([sys.executable, "-c", CHILD, str(work / "onevision"), str(work / "inputs.npz"),
                    str(work / "theirs.npz")], check=True, env=env, cwd=work)
    theirs = np.load(work / "theirs.npz", allow_pickle=True)
    ours_projected = np.asarray(project(cfg, params, vision_tower(cfg, params, pixels)))
    errors = {"vision tower + projector": rel_err(ours_projected, theirs["projected"]),
              "logits": rel_err(np.asarray(M.lm_logits(cfg, params, embeds)), theirs["logits"])}
    print(f"transformers {theirs['version']}: rope_theta {float(theirs['rope']):g}, missing or unexpected tensors: "
          f"{list(theirs['missing']) or 'none'}")
    for name, err in errors.items():
        print(f"  {name}: relative error {err:.2e}")
    sys.exit(0 if max(errors.values()) < TOL and not len(theirs["missing"]) else 1)


if __name__ == "__main__":
    main()
