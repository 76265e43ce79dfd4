"""The agent turn updates its KV cache in place: XLA's own memory analysis of the compiled turn (ahead of time,
nothing runs) shows scratch memory well under one cache copy. Shapes: the tiny model with 8 layers and a
16,384-slot cache at batch 32, so the cache (2.1 GB) dominates everything else; tools/aot_memory.py prints the
same table at 7B shapes."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import aot_memory  # noqa: E402


def test_agent_turn_scratch_is_well_under_one_cache_copy():
    cfg = aot_memory.probe_config("configs/tiny.yaml", "float32",
                                  ["agent.cache_capacity=16384", "model.llm.num_layers=8"])
    row = aot_memory.agent_turn(cfg, 32)
    assert row["cache"] > 2e9
    # The cache is carried through the layer scan and written in place; what the turn holds besides it is one
    # layer's K/V read per layer (1/8 of the cache here) and the activations. The bound is the 7B target (at most
    # 0.5x the cache at batch 32).
    assert row["temp_over_cache"] <= 0.5, row
    # The donated state comes back in the same buffers (the cache is most of the outputs).
    assert row["alias"] >= row["cache"]
