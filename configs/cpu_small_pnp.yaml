# ContextVLA (8 frames, stride 2, n=2) on the built-in pnp-twice task, on a CPU in minutes.
#   contextvla generate --task pnp-twice --episodes 200 --out data/pnp_twice
#   contextvla train --config configs/cpu_small_pnp.yaml
#   contextvla train --config configs/cpu_small_pnp.yaml --resume          # after an interruption
# Compare with the single-frame baseline:  ... policy.mode=single output_dir=runs/pnp_single
preset: cpu-small            # train preset: small policy, fp32, AdamW 3e-4, cosine, 2000 steps, batch 16
name: cpu_small_pnp
dataset:
  path: data/pnp_twice
  num_workers: 2
policy:
  mode: contextvla
  num_frames: 8
  frame_stride: 2
  compress_layer: 2
output_dir: runs/cpu_small_pnp
checkpoint: {every: 500, keep_last: 2}
