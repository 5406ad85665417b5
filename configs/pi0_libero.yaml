# pi0 + ContextVLA on LIBERO, with the paper's hyperparameters (appendix table):
# AdamW b=(0.9, 0.95), wd 1e-10, lr 2.5e-5, cosine (to 2.5e-6), 1000 warmup, batch 32, 60k steps.
#   accelerate launch --num_processes 8 -m contextvla train --config configs/pi0_libero.yaml
#   torchrun --nproc_per_node 8 -m contextvla train --config configs/pi0_libero.yaml
# batch_size is the global batch: 8 GPUs x 4 per GPU here (x grad_accum_steps, if set).
# Memory (24-48 GB cards): gradient_checkpointing=true, freeze.vision_tower=true, or
# distributed.strategy=fsdp (shards weights, gradients and optimizer state; resume needs the same GPU count).
preset: pi0
name: pi0_libero
dataset:
  path: HuggingFaceVLA/libero     # LeRobot v3.0 LIBERO (or a local directory in that layout)
  resize_images: true             # 256 px -> the policy's 224 px
  num_workers: 8
policy:
  cameras: [image, wrist_image]
  state_dim: 8
  action_dim: 7
  num_frames: 8
  frame_stride: 1
  compress_layer: 2
  n_action_steps: 5
  backbone: {pretrained: google/paligemma-3b-pt-224}
  conventions: {fps: 10}
precision: auto                   # bf16 autocast on GPUs that support it
gradient_checkpointing: false
output_dir: runs/pi0_libero
checkpoint: {every: 5000, keep_last: 3}
logging: {every: 50, tensorboard: true, wandb: false}
distributed: {strategy: ddp}
