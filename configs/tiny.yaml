# A tiny random model for tests and CPU runs: same code paths as the 7B, small widths.
# 112 px frames with 14 px patches -> an 8x8 grid -> 4x4 = 16 visual tokens per frame after 2x2 pooling.
model:
  vision: {hidden_size: 64, intermediate_size: 128, num_layers: 2, num_heads: 4, patch_size: 14, image_size: 112}
  llm:
    hidden_size: 128
    intermediate_size: 352
    num_layers: 2
    num_heads: 4
    num_kv_heads: 2
    head_dim: 32
    vocab_size: 1024
    rope_theta: 10000.0
  dtype: float32
  param_dtype: float32
agent:
  cache_capacity: 1024
  frame_store_capacity: 64
  max_instruction_tokens: 96
  # One prefill length and one cache prefix (the 7B defaults are 4 and 4): at this size every bucket is a branch
  # that costs compile time and saves no measurable run time on a CPU (the tiny agent's turn compiles in 4.7 s
  # instead of 11.5 s). tests/test_agent.py and tests/test_agent_pruning.py run the buckets and check them
  # against the full computation.
  prefill_buckets: 1
  slot_buckets: 1
  # No automatic window-start lanes in `eval` and `serve` (the 7B default is on) for the same reason: each lane
  # count is another window-start prefill in the program. `eval` of the quickstart's trained model on its 72
  # val_unseen episodes at batch 8 took 31.3 s with the lanes and 24.1 s without, the same metrics.
  # agent.start_lanes still turns them on; tests/test_agent_lanes.py and tests/test_eval_refill.py run them.
  auto_lanes: false
sim:
  height: 112
  width: 112
train:
  batch_size: 8
  learning_rate: 1.0e-3
  vision_learning_rate: 1.0e-3
  projector_learning_rate: 1.0e-3
  min_learning_rate: 1.0e-4
  warmup_ratio: 0.05
  checkpoint_every: 50
  log_every: 5
data:
  length_buckets: [384, 512, 1024]  # windows of the tiny model are 200-600 tokens
mesh: {data: 1, fsdp: -1, tensor: 1}
