# GR00T N1.5-style DiT head + ContextVLA on LIBERO (paper: AdamW b=(0.95, 0.999), wd 1e-5, lr 1e-4,
# cosine, 3000 warmup, batch 32, 60k steps, frozen backbone).
preset: groot
name: groot_libero
dataset:
  path: HuggingFaceVLA/libero
  resize_images: true
policy:
  cameras: [image, wrist_image]
  state_dim: 8
  action_dim: 7
  action_horizon: 16
  n_action_steps: 8
  num_frames: 8
  backbone: {pretrained: google/paligemma-3b-pt-224}
  conventions: {fps: 10}
output_dir: runs/groot_libero
