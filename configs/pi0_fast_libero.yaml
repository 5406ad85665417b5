# pi0-FAST + ContextVLA on LIBERO (paper: same optimizer as pi0, 30k steps; quantile normalization).
# Fit the FAST tokenizer on the dataset's action chunks first:  contextvla fit-fast ...
preset: pi0-fast
name: pi0_fast_libero
dataset:
  path: HuggingFaceVLA/libero
  resize_images: true
policy:
  cameras: [image, wrist_image]
  state_dim: 8
  action_dim: 7
  action_horizon: 10
  n_action_steps: 5
  num_frames: 8
  fast: {tokenizer: runs/fast_tokenizer_libero}
  backbone: {pretrained: google/paligemma-3b-pt-224}
  conventions: {fps: 10}
output_dir: runs/pi0_fast_libero
