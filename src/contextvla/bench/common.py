"""What the benchmarks share (``latency``, ``train_step``, ``flops``, ``memory_report``): the benchmark
config of a preset, random-weight policies and views of them, summaries, machine info, bar charts."""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ..config import ContextVLAConfig

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def bench_config(preset: str, *, mode: str = "contextvla", frames: int = 8, views: int = 2, head: str = "flow",
                 compress_layer: int | None = None, **overrides: Any) -> ContextVLAConfig:
    """The preset with the benchmark's frames/views/head, identity normalization and the bytes
    tokenizer (random weights: the text only has to have the right length)."""
    base = ContextVLAConfig.from_preset(preset)
    cams = list(base.cameras)[:views] + [f"view{i}" for i in range(len(base.cameras), views)]
    kw: dict[str, Any] = dict(mode=mode, num_frames=frames, cameras=cams, action_head=head, tokenizer="bytes",
                              normalization={"observation.state": "identity", "action": "identity"})
    if compress_layer is not None:
        kw["compress_layer"] = compress_layer
    if head == "fast" and "fast_tokenizer" not in overrides:
        kw["fast_tokenizer"] = synthetic_fast_tokenizer(base.action_horizon, base.action_dim)
        kw["max_text_len"] = max(base.max_text_len, 160)  # "Task: ..., State: <ints>;" is longer
    kw.update(overrides)
    return ContextVLAConfig.from_preset(preset, **kw)


def synthetic_fast_tokenizer(horizon: int, dim: int, vocab_size: int = 256, seed: int = 0) -> str:
    """A FAST tokenizer fitted on smooth synthetic chunks (random-weight latency benchmarks only:
    with random weights greedy decoding usually runs to ``fast_max_decode_len``, so the FAST rows
    measure the worst-case decode length). Returns its directory (a temporary one)."""
    import tempfile

    from ..tokenizers.fast import FASTTokenizer, smooth_action_chunks

    out = tempfile.mkdtemp(prefix="contextvla-bench-fast-")
    FASTTokenizer.fit(smooth_action_chunks(512, horizon, dim, seed), vocab_size=vocab_size, scale=10.0).save(out)
    return out


def build_policy(cfg: ContextVLAConfig, device: str = "cpu", dtype: str = "float32", seed: int = 0):
    """Random weights, created directly on ``device`` (fast for the pi0 dims on a GPU); backbone
    and head in ``dtype``, normalization in float32."""
    from ..policy import ContextVLAPolicy

    torch.manual_seed(seed)
    with torch.device(device):
        policy = ContextVLAPolicy(cfg, load_backbone_weights=False)
    policy.backbone.to(DTYPES[dtype])
    policy.head.to(DTYPES[dtype])
    return policy.eval()


def shared_view(policy: Any, **overrides: Any) -> Any:
    """The same policy (the very same modules and weights) under another config.

    Only for fields that do not change parameter shapes (``mode``, ``num_frames``,
    ``compress_layer``, ``frame_stride``, ``n_action_steps``). The view gets its own history/queue.
    """
    return policy.shared_view(**overrides)


def summarize(samples_ms: Sequence[float]) -> dict[str, Any]:
    xs = sorted(float(x) for x in samples_ms)
    if not xs:
        return {"median_ms": None, "p90_ms": None, "mean_ms": None, "min_ms": None, "samples_ms": []}

    def q(p: float) -> float:  # linear interpolation between order statistics
        pos = p * (len(xs) - 1)
        lo = int(pos)
        hi = min(lo + 1, len(xs) - 1)
        return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)

    return {"median_ms": q(0.5), "p90_ms": q(0.9), "mean_ms": sum(xs) / len(xs), "min_ms": xs[0],
            "samples_ms": [round(x, 3) for x in samples_ms]}


def machine_info(device: str) -> dict[str, Any]:
    info = {"platform": platform.platform(), "machine": platform.machine(), "python": platform.python_version(),
            "torch": torch.__version__, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def sync(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def bar_chart(path: str | Path, title: str, labels: Sequence[str], values: Sequence[float],
              errors: Sequence[float] | None = None, ylabel: str = "ms", second: dict[str, Any] | None = None) -> Path:
    """A PNG bar chart (``second``: an optional second panel with the same labels)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    panels = [(title, values, errors, ylabel)]
    if second:
        panels.append((second["title"], second["values"], second.get("errors"), second["ylabel"]))
    fig, axes = plt.subplots(1, len(panels), figsize=(max(5.0, 1.3 * len(labels)) * len(panels), 4.2), squeeze=False)
    for ax, (t, vals, errs, yl) in zip(axes[0], panels):
        vals = [float("nan") if v is None else v for v in vals]
        bars = ax.bar(range(len(labels)), vals, yerr=errs, capsize=4, color="#4a78b5")
        ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right")
        ax.set_ylabel(yl)
        ax.set_title(t, fontsize=10)
        for bar, v in zip(bars, vals):
            if not math.isnan(v):
                ax.annotate(f"{v:.1f}", (bar.get_x() + bar.get_width() / 2, v), ha="center", va="bottom", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
