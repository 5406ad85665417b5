"""FLOPs of a policy call and of a training step, and the bytes they hold, counted on the meta device.

No weights and no arithmetic: the policy is built on ``torch.device("meta")`` at any dimensions
(``--preset pi0`` included) and the very code paths of ``context`` and the heads run on shape-only
tensors under ``torch.utils.flop_counter.FlopCounterMode``, which counts every matmul / convolution /
attention the call dispatches (elementwise work is not counted). So the numbers are exact counts of
what the code asks for, independent of the machine; what they take on a given device is for
``bench latency`` / ``bench train`` (or ``scripts/gpu_check.sh``) to measure.

Call rows (one robot, ``batch`` samples): ``single``, ``full``, ``contextvla``, ``mem`` (uncached:
every frame through the vision tower each call) and ``contextvla+cache`` / ``mem+cache`` (the
streaming call's critical path; ``prepared``: the past's work done before the call, ``per_frame``:
the vision work done once per arriving frame; ``cache_bytes``: what the prepared past holds).

Train rows: ``single``, ``full``, ``contextvla-n<n>``, ``mem``: forward + backward FLOPs of the
flow-matching loss, and ``saved_bytes``: the tensors autograd saves for the backward pass (the
activations; parameters excluded, each saved tensor counted once), a lower bound of what training
holds on top of weights, gradients and optimizer state (no allocator overhead, no temporaries).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from .. import context
from ..modes import MEMORY
from .common import DTYPES, bench_config

META = torch.device("meta")


def _policy(cfg: Any, dtype: str):
    from ..policy import ContextVLAPolicy

    with META:
        policy = ContextVLAPolicy(cfg, load_backbone_weights=False)
    policy.backbone.to(DTYPES[dtype])
    policy.head.to(DTYPES[dtype])
    return policy


def _inputs(cfg: Any, b: int) -> dict[str, torch.Tensor]:
    h, w = cfg.image_size
    t, v = cfg.num_frames, len(cfg.cameras)
    return {"images": torch.empty(b, t, v, 3, h, w, device=META),
            "frame_pad": torch.zeros(b, t, dtype=torch.bool, device=META),
            "text_ids": torch.zeros(b, cfg.max_text_len, dtype=torch.long, device=META),
            "text_valid": torch.ones(b, cfg.max_text_len, dtype=torch.bool, device=META),
            "state": torch.empty(b, cfg.max_state_dim, device=META)}


def _count(fn: Callable[[], Any]) -> tuple[int, Any]:
    counter = FlopCounterMode(display=False)
    with counter:
        out = fn()
    return int(counter.get_total_flops()), out


def _bytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if t is not None)


def _noise(cfg: Any, b: int) -> torch.Tensor:
    return torch.empty(b, cfg.action_horizon, cfg.max_action_dim, device=META)


# ----------------------------------------------------------------------------------------------
# a policy call
# ----------------------------------------------------------------------------------------------
def call_row(policy: Any, cached: bool, b: int = 1) -> dict[str, Any]:
    """FLOPs of one call of ``policy`` (its config's mode); ``cached``: the streaming call's split."""
    cfg, bb = policy.config, policy.backbone
    x = _inputs(cfg, b)
    noise = _noise(cfg, b)

    def decode(prefix):
        return policy.head.predict(bb, prefix, x["state"], noise)

    with torch.no_grad():
        if not cached:
            flops, _ = _count(lambda: decode(context.encode(bb, cfg, x["images"], x["frame_pad"], x["text_ids"],
                                                            x["text_valid"])))
            return {"flops": flops}
        # the streaming call's stages (context.plan): per frame, the prepared past, then the critical path
        how = context.plan(bb, cfg)
        per_frame, feats = _count(lambda: context.embed_window(bb, cfg, how, x["images"]))
        per_frame //= cfg.num_frames
        prepared, past = _count(lambda: context.prepare_past(bb, cfg, how, feats[:, :-1], x["frame_pad"][:, :-1]))

        def call():
            feat = context.embed_window(bb, cfg, how, x["images"][:, -1:])[:, 0]
            current = context.current_tokens(bb, cfg, how, feat, past)
            return decode(context.encode_call(bb, cfg, how, current, past, bb.embed_text(x["text_ids"]),
                                              x["text_valid"]))

        critical, _ = _count(call)
        kept = [t for kv in past.kv for t in kv]  # the vision tower's keys/values (mem) or the blocks' (+ m)
        cache = _bytes(kept if how.path == MEMORY else kept + [past.hidden, past.context])
        history = (cfg.num_frames - 1) * _bytes([feats[:, 0]])
    return {"flops": critical, "prepared_flops": prepared, "per_frame_flops": per_frame, "cache_bytes": cache,
            "history_bytes": history}


# ----------------------------------------------------------------------------------------------
# a training step
# ----------------------------------------------------------------------------------------------
@contextmanager
def _saved_activations(params: set[int]):
    """Collect the tensors autograd saves for backward (not parameters, each once)."""
    seen: dict[int, torch.Tensor] = {}

    def pack(t: torch.Tensor):
        base = t._base if t._base is not None else t
        if id(t) not in params and id(base) not in params:
            seen.setdefault(id(t), t)
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        yield seen


def train_row(policy: Any, b: int) -> dict[str, Any]:
    cfg, bb = policy.config, policy.backbone
    x = _inputs(cfg, b)
    actions = torch.empty(b, cfg.action_horizon, cfg.max_action_dim, device=META)
    mask = torch.ones_like(actions)
    params = {id(p) for p in policy.parameters()}
    policy.train()
    counter = FlopCounterMode(display=False)
    with counter:
        with _saved_activations(params) as saved:
            prefix = context.encode(bb, cfg, x["images"], x["frame_pad"], x["text_ids"], x["text_valid"])
            loss = policy.head.loss(bb, prefix, x["state"], actions, mask, noise=torch.empty_like(actions),
                                    t=torch.full((b,), 0.5, device=META))
        forward = int(counter.get_total_flops())
        loss.backward()
    return {"flops": int(counter.get_total_flops()), "forward_flops": forward, "saved_bytes": _bytes(saved.values()),
            "params": sum(p.numel() for p in policy.parameters())}


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------
def run_flops(preset: str = "pi0", *, frames: int = 8, views: int = 2, batch: int = 1, train_batch: int = 1,
              dtype: str = "float32", compress_layer: int | None = None, overrides: dict[str, Any] | None = None,
              log: Callable[[str], None] | None = print) -> dict[str, Any]:
    log = log or (lambda s: None)
    overrides = overrides or {}
    result: dict[str, Any] = {"benchmark": "flops", "preset": preset, "frames": frames, "views": views,
                              "batch": batch, "train_batch": train_batch, "dtype": dtype, "overrides": overrides,
                              "calls": {}, "train": {}, "skipped": {}}
    base = bench_config(preset, frames=frames, views=views, compress_layer=compress_layer, **overrides)
    calls = [("single", "single", False), ("full", "full", False), ("contextvla", "contextvla", False),
             ("contextvla+cache", "contextvla", True), ("mem", "mem", False), ("mem+cache", "mem", True)]
    n = base.compress_layer
    trains = [("single", "single", None), ("full", "full", None), (f"contextvla-n{n}", "contextvla", n),
              ("mem", "mem", None)]
    for name, mode, cached in calls:
        try:
            cfg = base.replace(mode=mode, num_frames=1 if mode == "single" else frames)
        except ValueError as e:  # e.g. mem on a Qwen2.5-VL preset
            result["skipped"][name] = str(e)
            continue
        if cached and not (cfg.past_layers or cfg.uses_memory):
            result["skipped"][name] = "no past frame to cache"
            continue
        log(f"  call {name}")
        result["calls"][name] = call_row(_policy(cfg, dtype), cached, batch)
    for name, mode, layer in trains:
        try:
            cfg = base.replace(mode=mode, num_frames=1 if mode == "single" else frames,
                               **({"compress_layer": layer} if layer else {}))
        except ValueError as e:
            result["skipped"][f"train {name}"] = str(e)
            continue
        log(f"  train step {name}")
        result["train"][name] = train_row(_policy(cfg, dtype), train_batch)
    result["config"] = {"num_layers": base.num_layers, "compress_layer": n,
                        "tokens_per_frame": context.frame_tokens(base),
                        "vision_layers": base.backbone.vision.num_hidden_layers,
                        "mem_temporal_every": base.mem_temporal_every,
                        "num_inference_steps": base.num_inference_steps, "max_text_len": base.max_text_len}
    return result


def format_table(result: dict[str, Any]) -> str:
    g = 1e9
    lines = [f"FLOPs counted on the meta device: preset {result['preset']}, {result['frames']} frames x "
             f"{result['views']} views, {result['dtype']} (matmul/conv/attention only)",
             f"  {'call':<18} {'GFLOP':>10} {'x single':>9} {'prepared GFLOP':>15} {'per frame GFLOP':>16} "
             f"{'cache MB':>9}"]
    single = result["calls"].get("single", {}).get("flops")
    for name, row in result["calls"].items():
        rel = f"{row['flops'] / single:.2f}x" if single else ""
        prep = f"{row['prepared_flops'] / g:.1f}" if "prepared_flops" in row else ""
        frame = f"{row['per_frame_flops'] / g:.1f}" if "per_frame_flops" in row else ""
        cache = f"{row['cache_bytes'] / 2**20:.1f}" if "cache_bytes" in row else ""
        lines.append(f"  {name:<18} {row['flops'] / g:>10.1f} {rel:>9} {prep:>15} {frame:>16} {cache:>9}")
    lines.append(f"  {'train step':<18} {'GFLOP':>10} {'x single':>9} {'saved activations MB':>22}")
    single = result["train"].get("single", {}).get("flops")
    for name, row in result["train"].items():
        rel = f"{row['flops'] / single:.2f}x" if single else ""
        lines.append(f"  {name:<18} {row['flops'] / g:>10.1f} {rel:>9} {row['saved_bytes'] / 2**20:>22.1f}")
    for name, why in result["skipped"].items():
        lines.append(f"  {name}: skipped ({why})")
    return "\n".join(lines)


def write_outputs(result: dict[str, Any], out: str | Path) -> tuple[Path, Path | None]:
    """The JSON; for a sweep over frame counts (``{"sweep": [...]}``) also a PNG next to it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return out, plot_sweep(result["sweep"], out.with_suffix(".png")) if "sweep" in result else None


SWEEP_LINES = (("contextvla", "flops", "-", "contextvla: uncached call"),
               ("mem", "flops", "-", "mem: uncached call"),
               ("contextvla+cache", "flops", "--", "contextvla+cache: call (critical path)"),
               ("mem+cache", "flops", "--", "mem+cache: call (critical path)"),
               ("contextvla+cache", "prepared_flops", ":", "contextvla+cache: prepared past"),
               ("mem+cache", "prepared_flops", ":", "mem+cache: prepared past"))
COLORS = {"single": "#555555", "full": "C1", "contextvla": "C2", "mem": "C3"}


def _color(name: str) -> str:
    return COLORS.get(name.split("+")[0].split("-n")[0], "C0")


def plot_sweep(sweep: list[dict[str, Any]], path: Path) -> Path:
    """Call FLOPs (left) and training FLOPs / saved activations (right) against the number of frames."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    xs = [r["frames"] for r in sweep]
    fig, (left, mid, right) = plt.subplots(1, 3, figsize=(14, 4))
    for row, key, style, label in SWEEP_LINES:  # full is left out: at 8 frames it is 7.5x single
        ys = [r["calls"].get(row, {}).get(key) for r in sweep]
        left.plot(xs, [y / 1e12 if y is not None else float("nan") for y in ys], style, marker="o",
                  color=_color(row), label=label)
    left.plot(xs, [r["calls"]["single"]["flops"] / 1e12 for r in sweep], "-", color=_color("single"), label="single")
    left.set(xlabel="frames", ylabel="TFLOP", title="one call (matmul / attention FLOPs; full off the chart)")
    for k in sweep[-1]["train"]:
        mid.plot(xs, [r["train"].get(k, {}).get("flops", float("nan")) / 1e12 for r in sweep], "o-",
                 color=_color(k), label=k)
        right.plot(xs, [r["train"].get(k, {}).get("saved_bytes", float("nan")) / 2**30 for r in sweep], "o-",
                   color=_color(k), label=k)
    mid.set(xlabel="frames", ylabel="TFLOP", title="training step, forward + backward")
    right.set(xlabel="frames", ylabel="GiB", title="activations saved for backward")
    for ax in (left, mid, right):
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    first = sweep[0]
    fig.suptitle(f"counted on the meta device: preset {first['preset']}, {first['views']} views, "
                 f"batch {first['batch']} / train batch {first['train_batch']}, {first['dtype']}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
