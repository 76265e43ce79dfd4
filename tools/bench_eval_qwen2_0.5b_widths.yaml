# tools/bench_eval.py --config: Qwen2-0.5B's LLM widths (hidden 896, 14 heads, 2 kv heads of 64, MLP 4864,
# rope theta 1e6) with only 2 layers, a 1,024-token vocabulary (the tiny tokenizer) and tiny.yaml's vision tower
# (112 px frames, 16 visual tokens per frame), so a batch-32 500-step run fits 2 CPU cores.
model:
  vision: {hidden_size: 64, intermediate_size: 128, num_layers: 2, num_heads: 4, patch_size: 14, image_size: 112}
  llm:
    hidden_size: 896
    intermediate_size: 4864
    num_layers: 2
    num_heads: 14
    num_kv_heads: 2
    head_dim: 64
    vocab_size: 1024
    rope_theta: 1000000.0
  dtype: float32
  param_dtype: float32
agent:
  cache_capacity: 1024
  frame_store_capacity: 64
  max_instruction_tokens: 96
sim:
  height: 112
  width: 112
