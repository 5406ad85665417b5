"""``contextvla demo``: a first look at the policy API on a CPU in about a minute.

Builds the ``tiny`` ContextVLA policy (random weights), trains it for a few steps on one
synthetic multi-frame batch, prints the loss going down, and samples an action chunk; then shows
what the context compression does to the sequence length at each backbone block.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tqdm import tqdm


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=50, help="training steps on the synthetic batch")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="where the demo writes its files")
    p.add_argument("--seed", type=int, default=0)


def synthetic_batch(cfg, batch_size: int = 4, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    batch = {f"observation.images.{c}": torch.rand(batch_size, cfg.num_frames, 3, h, w, generator=g)
             for c in cfg.cameras}
    batch["observation.state"] = torch.randn(batch_size, cfg.state_dim, generator=g)
    # a smooth target chunk per sample
    t = torch.linspace(0, 1, cfg.action_horizon)
    phase = torch.rand(batch_size, 1, cfg.action_dim, generator=g) * 6.28
    batch["action"] = torch.sin(t[None, :, None] * 3 + phase)
    batch["task"] = ["pick up the cube"] * batch_size
    return batch


def run(args: argparse.Namespace) -> int:
    from . import ContextVLAConfig, ContextVLAPolicy

    start = time.perf_counter()
    torch.manual_seed(args.seed)
    cfg = ContextVLAConfig.from_preset(args.preset, normalization={"observation.state": "identity",
                                                                   "action": "identity"})
    policy = ContextVLAPolicy(cfg)
    n_params = sum(p.numel() for p in policy.parameters())
    print(f"ContextVLA policy '{args.preset}': {n_params / 1e6:.2f}M parameters, mode={cfg.mode}, "
          f"{cfg.num_frames} frames x {len(cfg.cameras)} views, context token at block {cfg.compress_layer} "
          f"of {cfg.num_layers}")
    batch = synthetic_batch(cfg, seed=args.seed)
    policy.eval()
    prefix = policy.encode(policy.prepare_observation(batch))
    print("tokens per backbone block:", prefix.layer_lengths)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    bar = tqdm(range(args.steps), desc="training on one synthetic batch")
    for _ in bar:
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
        bar.set_postfix(loss=f"{metrics['loss']:.3f}")
    k = max(1, len(losses) // 10)
    first, last = sum(losses[:k]) / k, sum(losses[-k:]) / k
    print(f"loss: first {k} steps {first:.3f} -> last {k} steps {last:.3f}")
    policy.eval()
    chunk = policy.predict_action_chunk(batch)
    print("predicted action chunk (sample 0, first 3 steps):")
    print(chunk[0, :3].numpy().round(3))
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"preset": args.preset, "params": n_params, "steps": args.steps, "loss_first": first,
               "loss_last": last, "tokens_per_block": prefix.layer_lengths,
               "seconds": round(time.perf_counter() - start, 1)}
    (args.out / "core_demo.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {args.out / 'core_demo.json'} ({summary['seconds']} s)")
    return 0
