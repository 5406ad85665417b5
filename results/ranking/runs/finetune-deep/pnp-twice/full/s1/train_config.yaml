preset: cpu-deep
name: cpu-deep
policy_preset: deep
policy:
  mode: full
  num_frames: 8
init_from: /work/main/results/ranking/base/run/final
dataset:
  path: /work/main/results/ranking/data/pnp-twice
  revision: null
  episodes: null
  resize_images: false
  stats_path: null
  compute_stats: false
  num_workers: 0
  cache_frames: true
  shuffle: true
  pin_memory: null
  prefetch_factor: 2
  loader_timeout_s: 0.0
  verify: true
  skip_bad_episodes: false
  conventions:
    image_orientation: null
    gripper: null
    action_space: null
output_dir: /work/main/results/ranking/runs/finetune-deep/pnp-twice/full/s1
overwrite: true
steps: 1500
batch_size: 32
grad_accum_steps: 1
grad_clip_norm: 1.0
max_nonfinite_steps: 5
precision: fp32
gradient_checkpointing: false
device: cpu
seed: 1
num_threads: null
optimizer:
  name: adamw
  lr: 0.001
  betas:
  - 0.9
  - 0.95
  eps: 1.0e-08
  weight_decay: 0.0001
  decay_norms_and_biases: true
scheduler:
  name: cosine
  warmup_steps: 200
  decay_steps: null
  min_lr_ratio: 0.05
freeze:
  vision_tower: false
  projector: false
  language_model: false
  backbone: false
  patterns: []
train_expert_only: false
lora:
  enabled: false
  backbone:
    enabled: true
    rank: 16
    alpha: 16.0
    dropout: 0.0
    target_modules:
    - q_proj
    - k_proj
    - v_proj
    - o_proj
    - gate_proj
    - up_proj
    - down_proj
  expert:
    enabled: true
    rank: 32
    alpha: 32.0
    dropout: 0.0
    target_modules:
    - q_proj
    - k_proj
    - v_proj
    - o_proj
    - gate_proj
    - up_proj
    - down_proj
frozen_dtype: auto
ema:
  enabled: false
  decay: 0.999
  warmup: true
  update_every: 1
checkpoint:
  every: 250
  keep_last: 1
  save_final: true
  checksum: true
logging:
  every: 25
  progress_bar: true
  tensorboard: true
  wandb: false
  wandb_project: contextvla
  wandb_entity: null
  loss_curve: true
  rank_logs: false
distributed:
  strategy: ddp
  find_unused_parameters: true
  fsdp_version: 1
  fsdp_sharding: FULL_SHARD
  fsdp_wrap:
  - DecoderBlock
  - SiglipEncoderLayer
  - Qwen2_5_VLVisionBlock
  fsdp_cpu_offload: false
