"""Bitwise numerics reference: sha256 digests of what the policy computes, in every mode x head x backbone.

    PYTHONPATH=src python scripts/numerics_reference.py --write tests/fixtures/numerics_reference.json
    PYTHONPATH=src python scripts/numerics_reference.py --check tests/fixtures/numerics_reference.json

For every supported combination of mode (single, full, full_causal, contextvla, drop, mem), action
head (flow, fast, dit) and backbone preset (PaliGemma ``tiny``, Qwen2.5-VL ``qwen_tiny``), on random
weights (seeded) and mean_std normalization with fixed statistics:

- ``loss``: the training loss of one seeded batch (the head samples its noise / time from the seeded
  global generator), and ``grads``: every parameter's gradient of it;
- ``chunk``: ``predict_action_chunk`` with fixed noise;
- ``stream``: the actions of ``inference.StreamingPolicy.select_action`` over ``STEPS`` control steps
  (the cached path: calls every ``n_action_steps``, the past prepared in between);
- ``select``: ``ContextVLAPolicy.select_action`` over the same steps (uncached);

plus ``train``: a few steps of the ``Trainer`` on a tiny generated dataset (its per-step losses and
final weights). Combinations the configuration rejects are listed under ``skipped`` with the reason.

Each entry is the sha256 of the exact bytes (dtype, shape and data) and a few float summaries for
diagnosis (sum, absolute max). Everything runs on one thread with fixed seeds, on the CPU, with the
kernels held to AVX2 (``PINNED_ISA``): torch, MKL and oneDNN otherwise pick AVX-512 kernels where the
CPU has them, and those round differently (every digest differed on an AVX-512 machine), so without
the pin the reference would hold only on the kind of machine that wrote it. The script re-runs itself
with the pin when it is not set.
``tests/test_numerics_reference.py`` recomputes it and asserts bitwise equality: a refactor that
changes no arithmetic keeps every digest.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import torch

MODES = ("single", "full", "full_causal", "contextvla", "drop", "mem")
# Read when torch / MKL / oneDNN load, so they must be in the environment before the process starts.
PINNED_ISA = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"}


def isa_is_pinned() -> bool:
    return all(os.environ.get(k) == v for k, v in PINNED_ISA.items())


def isa_problem() -> str | None:
    """Why this CPU cannot reproduce the reference (None: it can)."""
    cap = torch.backends.cpu.get_cpu_capability()
    if cap not in ("AVX2", "AVX512"):
        return f"the reference is computed with AVX2 kernels; this CPU's torch capability is {cap!r}"
    return None
HEADS = ("flow", "fast", "dit")
BACKBONES = ("tiny", "qwen_tiny")
STEPS = 6
BATCH = 2
TRAIN_RUNS = (("tiny", "contextvla", "flow"), ("qwen_tiny", "full_causal", "fast"))
TRAIN_STEPS = 3


def digest(t: torch.Tensor) -> dict[str, Any]:
    t = t.detach().cpu().contiguous()
    h = hashlib.sha256(f"{t.dtype}{tuple(t.shape)}".encode())
    h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    f = t.double()
    return {"sha256": h.hexdigest(), "shape": list(t.shape), "sum": float(f.sum()) if t.numel() else 0.0,
            "absmax": float(f.abs().max()) if t.numel() else 0.0}


def digest_many(named: list[tuple[str, torch.Tensor]]) -> dict[str, Any]:
    h = hashlib.sha256()
    total = 0.0
    for name, t in named:
        h.update(name.encode())
        h.update(digest(t)["sha256"].encode())
        total += float(t.detach().double().abs().sum())
    return {"sha256": h.hexdigest(), "count": len(named), "abs_sum": total}


def stats_for(state_dim: int, action_dim: int) -> dict[str, dict[str, list[float]]]:
    return {"observation.state": {"mean": [0.1 * (i + 1) for i in range(state_dim)],
                                  "std": [0.5 + 0.25 * i for i in range(state_dim)]},
            "action": {"mean": [0.05 * (i - 1) for i in range(action_dim)],
                       "std": [0.8 + 0.1 * i for i in range(action_dim)]}}


def fit_fast_tokenizer(directory: Path) -> str:
    from contextvla.tokenizers.fast import FASTTokenizer, smooth_action_chunks

    FASTTokenizer.fit(smooth_action_chunks(300, 8, 3, 0), vocab_size=256, scale=10.0).save(directory)
    return str(directory)


def make_config(preset: str, mode: str, head: str, fast_dir: str):
    from contextvla import ContextVLAConfig

    fields: dict[str, Any] = dict(mode=mode, action_head=head, num_frames=3, frame_stride=2, n_action_steps=2,
                                  normalization={"observation.state": "mean_std", "action": "mean_std"})
    if head == "fast":  # constrained: every sequence decodes, so the chunks depend on the logits (random weights)
        fields.update(fast_tokenizer=fast_dir, max_text_len=64, fast_constrained_decoding=True)
    return ContextVLAConfig.from_preset(preset, **fields)


def batch_for(cfg, seed: int = 0) -> dict[str, Any]:
    from contextvla.tokenizers.fast import smooth_action_chunks

    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    t = cfg.num_frames
    batch: dict[str, Any] = {f"observation.images.{c}": torch.rand(BATCH, t, 3, h, w, generator=g) for c in cfg.cameras}
    for c in cfg.cameras:  # the oldest frame of the second sample is episode-start padding
        pad = torch.zeros(BATCH, t, dtype=torch.bool)
        pad[1, 0] = True
        batch[f"observation.images.{c}_is_pad"] = pad
    batch["observation.state"] = torch.randn(BATCH, cfg.state_dim, generator=g)
    smooth = torch.tensor(smooth_action_chunks(BATCH, cfg.action_horizon, cfg.action_dim, seed + 1),
                          dtype=torch.float32)
    batch["action"] = smooth * 0.8 + 0.05  # raw actions whose normalized chunks stay near the FAST fit range
    pad = torch.zeros(BATCH, cfg.action_horizon, dtype=torch.bool)
    pad[0, -2:] = True
    batch["action_is_pad"] = pad
    batch["task"] = ["pick up the red cube", "open the drawer"]
    return batch


def episode_for(cfg, seed: int = 5) -> tuple[list[dict[str, Any]], list[torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    obs, noise = [], []
    for _ in range(STEPS):
        o: dict[str, Any] = {f"observation.images.{c}": torch.rand(BATCH, 3, h, w, generator=g) for c in cfg.cameras}
        o["observation.state"] = torch.randn(BATCH, cfg.state_dim, generator=g)
        o["task"] = ["pick up the red cube", "open the drawer"]
        obs.append(o)
        noise.append(torch.randn(BATCH, cfg.action_horizon, cfg.max_action_dim, generator=g))
    return obs, noise


def policy_entry(cfg) -> dict[str, Any]:
    from contextvla import ContextVLAPolicy
    from contextvla.inference import StreamingPolicy

    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg, stats_for(cfg.state_dim, cfg.action_dim))
    batch = batch_for(cfg)
    policy.train()
    torch.manual_seed(1)
    loss, _ = policy(batch)
    loss.backward()
    grads = [(n, p.grad) for n, p in sorted(policy.named_parameters()) if p.grad is not None]
    policy.zero_grad(set_to_none=True)
    policy.eval()
    noise = torch.randn(BATCH, cfg.action_horizon, cfg.max_action_dim, generator=torch.Generator().manual_seed(2))
    chunk = policy.predict_action_chunk(batch, noise=noise)
    tokens = None
    if cfg.action_head == "fast":  # unconstrained greedy decoding too (random weights: no "|", the "hold" fallback)
        torch.manual_seed(0)
        free = ContextVLAPolicy(cfg.replace(fast_constrained_decoding=False), stats_for(cfg.state_dim, cfg.action_dim))
        free.eval().predict_action_chunk(batch, noise=noise)
        tokens = free.head.last_decode["tokens"]
        obs = policy.prepare_observation(batch)
        _, logits = policy.head.generate(policy.backbone, policy.encode(obs), return_logits=True)
    extra: dict[str, Any] = {}
    if cfg.action_head != "fast":  # real-time chunking: the guided sampler toward a previous chunk's left-over
        from contextvla.heads.rtc import RTCInputs

        rtc = RTCInputs(prev_chunk_left_over=chunk[:, 3:].clone(), inference_delay=2)
        extra["rtc_chunk"] = digest(policy.predict_action_chunk(batch, noise=noise, rtc=rtc))
    if cfg.mode == "contextvla":  # gradient checkpointing: the same loss and gradients
        policy.train()
        policy.gradient_checkpointing = True
        torch.manual_seed(1)
        ck_loss, _ = policy(batch)
        ck_loss.backward()
        extra["checkpointed_loss"] = digest(ck_loss)
        extra["checkpointed_grads"] = digest_many([(n, p.grad) for n, p in sorted(policy.named_parameters())
                                                   if p.grad is not None])
        policy.zero_grad(set_to_none=True)
        policy.gradient_checkpointing = False
        policy.eval()
    obs, step_noise = episode_for(cfg)
    stream = StreamingPolicy(policy)
    stream.reset()
    streamed, hits = [], []
    for o, n in zip(obs, step_noise):
        streamed.append(stream.select_action(o, noise=n))
        hits.append(stream.timings.get("cache_hit") if stream.timings.get("step") == len(streamed) - 1 else "-")
    stream.close()
    policy.reset()
    selected = [policy.select_action(o, noise=n) for o, n in zip(obs, step_noise)]
    return {"loss": digest(loss), "grads": digest_many(grads), "chunk": digest(chunk),
            "stream": digest(torch.stack(streamed)), "select": digest(torch.stack(selected)),
            "stream_cache_hits": [h if h == "-" else (None if h is None else bool(h)) for h in hits],
            "caches_past": bool(stream.caches_past), **extra,
            **({"fast_unconstrained_tokens": digest(tokens), "fast_decode_logits": digest(logits)}
               if tokens is not None else {})}


def train_entry(preset: str, mode: str, head: str, fast_dir: str, root: Path) -> dict[str, Any]:
    from contextvla.data.bench import write_synthetic_dataset
    from contextvla.train import Trainer, load_config

    data = root / "data"
    if not data.exists():  # matches the tiny presets: cameras front/wrist, 32 px, state 4, action 3
        write_synthetic_dataset(data, episodes=2, length=16, image_size=(32, 32), state_dim=4, action_dim=3)
    run = root / f"run-{preset}-{mode}-{head}"
    extra = [f"policy.fast_tokenizer={fast_dir}", "policy.max_text_len=64"] if head == "fast" else []
    cfg = load_config(preset="tiny", overrides=[
        f"policy_preset={preset}", f"dataset.path={data}", f"output_dir={run}", f"steps={TRAIN_STEPS}",
        "batch_size=2", "seed=3",
        f"policy.mode={mode}", f"policy.action_head={head}", "policy.num_frames=3", "policy.frame_stride=2",
        "logging.progress_bar=false", "logging.tensorboard=false", "logging.loss_curve=false", *extra])
    trainer = Trainer(cfg)
    result = trainer.train()
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    weights = [(n, p) for n, p in sorted(trainer.policy.named_parameters())]
    return {"losses": losses, "loss": result.loss, "weights": digest_many(weights)}


def compute(log=lambda s: None) -> dict[str, Any]:
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    logging.disable(logging.WARNING)  # FAST decode fallbacks, the trainer's notes: expected with random weights
    try:
        return _compute(log)
    finally:
        logging.disable(logging.NOTSET)
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)


def _compute(log) -> dict[str, Any]:
    out: dict[str, Any] = {"combinations": {}, "skipped": {}, "train": {}}
    with tempfile.TemporaryDirectory(prefix="contextvla-numerics-") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        root = Path(tmp)
        fast_dir = fit_fast_tokenizer(root / "fast")
        for preset in BACKBONES:
            for head in HEADS:
                for mode in MODES:
                    key = f"{preset}/{head}/{mode}"
                    try:
                        cfg = make_config(preset, mode, head, fast_dir)
                    except ValueError as e:
                        out["skipped"][key] = str(e)
                        log(f"{key}: skipped ({e})")
                        continue
                    out["combinations"][key] = policy_entry(cfg)
                    log(f"{key}: done")
        for preset, mode, head in TRAIN_RUNS:
            key = f"{preset}/{head}/{mode}"
            out["train"][key] = train_entry(preset, mode, head, fast_dir, root)
            log(f"train {key}: done")
    return out


def differences(ref: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human-readable list of what differs (empty = bitwise identical)."""
    out = []
    for section in ("combinations", "train", "skipped"):
        a, b = ref.get(section, {}), new.get(section, {})
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                out.append(f"{section}/{key}: only in {'the new run' if key not in a else 'the reference'}")
            elif a[key] != b[key] and section != "skipped":  # (a rejection's wording may change, not its presence)
                if isinstance(a[key], dict):
                    for item in sorted(set(a[key]) | set(b[key])):
                        if a[key].get(item) != b[key].get(item):
                            out.append(f"{section}/{key}/{item}: {a[key].get(item)} != {b[key].get(item)}")
                else:
                    out.append(f"{section}/{key}: {a[key]!r} != {b[key]!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", help="compute and write the reference JSON here")
    g.add_argument("--check", help="compute and compare with this reference JSON (exit 1 on any difference)")
    args = p.parse_args(argv)
    if not isa_is_pinned():
        argv = sys.argv[1:] if argv is None else list(argv)
        os.execve(sys.executable, [sys.executable, str(Path(__file__).resolve()), *argv],
                  {**os.environ, **PINNED_ISA})
    if isa_problem():
        print(f"numerics_reference: {isa_problem()}", file=sys.stderr)
        return 2
    result = compute(log=lambda s: print(s, file=sys.stderr))
    if args.write:
        Path(args.write).parent.mkdir(parents=True, exist_ok=True)
        Path(args.write).write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.write}: {len(result['combinations'])} combinations, {len(result['skipped'])} skipped, "
              f"{len(result['train'])} training runs")
        return 0
    diff = differences(json.loads(Path(args.check).read_text()), result)
    for line in diff:
        print(line)
    print("bitwise identical" if not diff else f"{len(diff)} difference(s)")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
