"""A trained model exported to the llava-hf layout gives, in transformers, the greedy actions our agent gives.

    python tools/check_export_actions.py --model runs/quickstart/train --trajectories DIR [--episodes 3] [--turns 8]

For each of the first N episodes of a trajectory folder (e.g. the oracle's val_unseen trajectories that
tools/learning_curve.py collects), our StreamingAgent runs the turns of the first window on the recorded frames;
the model exported with `streamvln-jax export --layout onevision` and loaded by transformers'
LlavaOnevisionForConditionalGeneration is given the same dialogue and must pick the same action at every decision.
Prints one line per episode and exits 1 on a disagreement.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a model folder (model.yaml, params/, tokenizer files)")
    parser.add_argument("--trajectories", required=True, help="a trajectory folder (annotations.json + frames)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--turns", type=int, default=8, help="turns of the first window (8 at most)")
    parser.add_argument("--config", default=None, help="agent settings (default configs/tiny.yaml)")
    args = parser.parse_args(argv)

    import torch
    from transformers import LlavaOnevisionForConditionalGeneration

    from streamvln_jax import testing
    from streamvln_jax.agent import StreamingAgent
    from streamvln_jax.config import load_config
    from streamvln_jax.convert.export import export
    from streamvln_jax.convert.reference import agent_turns, transformers_turn_actions
    from streamvln_jax.data.trajectories import load_frame, load_trajectories
    from streamvln_jax.model import load_pretrained
    from streamvln_jax.text.tokenizer import load_tokenizer

    model_cfg, params = load_pretrained(args.model, "float32")
    config = dataclasses.replace(load_config(args.config or str(testing.TINY_CONFIG)), model=model_cfg)
    tokenizer = load_tokenizer(args.model)
    agent = StreamingAgent(config, params, tokenizer, batch_size=1)
    with tempfile.TemporaryDirectory() as tmp:
        dst = os.path.join(tmp, "onevision")
        export(args.model, dst, layout="onevision", dtype="float32")
        reference = LlavaOnevisionForConditionalGeneration.from_pretrained(dst, dtype=torch.float32).eval()
    agree = True
    for episode in load_trajectories([args.trajectories]).episodes[: args.episodes]:
        step = config.agent.actions_per_turn  # a turn every actions_per_turn recorded steps
        frames = [load_frame(p) for p in episode.frame_paths[::step][: args.turns]]
        turns, ours = agent_turns(agent, episode.instructions[0], frames)
        theirs = transformers_turn_actions(reference, tokenizer, episode.instructions[0], turns)
        agree &= theirs == ours
        print(f"{episode.name}: {len(ours)} decisions, ours {ours}, transformers {theirs}: "
              f"{'same' if theirs == ours else 'DIFFERENT'}", flush=True)
    return 0 if agree else 1


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.exit(main())
