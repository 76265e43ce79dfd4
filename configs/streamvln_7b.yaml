# StreamVLN on LLaVA-Video-7B-Qwen2: the paper's shapes and hyper-parameters
# (docs/streamvln_facts.md, "Model data path", "Training hyper-parameters").
model:
  vision: {hidden_size: 1152, intermediate_size: 4304, num_layers: 26, num_heads: 16, patch_size: 14, image_size: 384}
  llm:
    hidden_size: 3584
    intermediate_size: 18944
    num_layers: 28
    num_heads: 28
    num_kv_heads: 4
    head_dim: 128
    vocab_size: 152064
    rope_theta: 1000000.0
    rms_norm_eps: 1.0e-6
  dtype: bfloat16
  param_dtype: bfloat16
  remat: full  # gradient checkpointing on, as the official run (docs/streamvln_facts.md, "Training hyper-parameters")
agent:
  window_turns: 8
  actions_per_turn: 4
  memory_frames: 8
  cache_capacity: 4096
sim:
  height: 384
  width: 384
train:
  batch_size: 128
  learning_rate: 2.0e-5
  vision_learning_rate: 5.0e-6
  projector_learning_rate: 2.0e-5
  min_learning_rate: 1.85e-5
  warmup_ratio: 0.075
  weight_decay: 0.0
  grad_clip: 1.0
  master_dtype: float32
  checkpoint_every: 500
data:
  num_frames: 32
  augment: true
  frame_decoder: pil  # ffmpeg gains nothing on augmented frames (docs/training.md, "Input throughput per source")
  length_buckets: [2048, 3072, 4096]
mesh: {data: 1, fsdp: -1, tensor: 1}
