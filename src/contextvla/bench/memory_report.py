"""``contextvla bench memory``: the fine-tuning memory table from the analytic model, the model
against measured ``bench train`` rows, and peak memory against history length (JSON + PNG).

The table is for a GPU (``device="cuda"``: CUDA's foreach AdamW temporaries), bf16: peak
``torch.cuda.max_memory_allocated`` as the model predicts it, per regime x mode x gradient
checkpointing, at batch 1 and 4 and the largest batch that fits ``budget_gb`` (22 GB: a 24 GB
card minus the CUDA context and allocator slack). Measured rows are compared with the model's
prediction for their device:

- the step's peak of live tensor memory (``tensor_step_peak``, :mod:`.live_memory`: what
  ``torch.cuda.max_memory_allocated`` counts, measured on any device) against the model's peak
  above the weights and AdamW's moments -- the check of the model itself;
- on a CPU, the peak RSS growth (``rss_delta``: the step's tensors plus what the CPU allocator and
  kernels keep) against ``peak - weights`` (AdamW's moments are allocated in the first step);
- the bytes autograd saved, exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from .common import bench_config
from .memory_model import GB, REGIMES, Setup, estimate, history_curve

MODES = (("single", "single", None), ("full", "full", None), ("contextvla-n2", "contextvla", 2))
MB = 2 ** 20


def _config(preset: str, mode: str, frames: int, views: int, n: int | None, overrides: dict[str, Any]):
    return bench_config(preset, mode=mode, frames=1 if mode == "single" else frames, views=views, compress_layer=n,
                        **overrides)


def largest_batch(setup: Setup, budget: float, limit: int = 512) -> int:
    """The largest batch whose predicted peak stays within ``budget`` bytes (0 if batch 1 does not)."""
    def fits(b: int) -> bool:
        return estimate(Setup(**{**setup.__dict__, "batch": b}))["peak"] <= budget

    if not fits(1):
        return 0
    lo, hi = 1, 2
    while hi <= limit and fits(hi):
        lo, hi = hi, hi * 2
    hi = min(hi, limit + 1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


def gpu_table(preset: str = "pi0", *, frames: int = 8, views: int = 2, regimes: Iterable[str] = REGIMES,
              checkpointing: Sequence[bool] = (False, True), batches: Sequence[int] = (1, 4), budget_gb: float = 22.0,
              overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    rows = []
    for regime in regimes:
        for name, mode, n in MODES:
            cfg = _config(preset, mode, frames, views, n, overrides or {})
            for ck in checkpointing:
                base = Setup(cfg, regime=regime, checkpointing=ck, precision="bf16", device="cuda")
                row: dict[str, Any] = {"regime": regime, "mode": name, "checkpointing": ck, "frames": cfg.num_frames}
                for b in batches:
                    est = estimate(Setup(**{**base.__dict__, "batch": b}))
                    row[f"peak_gb_b{b}"] = est["peak"] / GB
                    if b == batches[0]:
                        row.update(weights_gb=est["weights"] / GB, optimizer_gb=est["optimizer"] / GB,
                                   gradients_gb=est["gradients"] / GB, activations_gb=est["activations"] / GB,
                                   peak_phase=est["peak_phase"], trainable=est["trainable"])
                row["max_batch_within_budget"] = largest_batch(base, budget_gb * GB)
                rows.append(row)
    return rows


def compare(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """Measured ``bench train`` rows next to the model's prediction for the same setup."""
    out = []
    for path in paths:
        res = json.loads(Path(path).read_text())
        cuda = str(res.get("device", "cpu")).startswith("cuda")
        for name, r in res.get("rows", {}).items():
            if r.get("model_peak_mb") is None:
                continue
            item = {"file": Path(path).name, "row": name, "overrides": res.get("overrides", {}),
                    "frames": r.get("num_frames"), "median_ms": r.get("median_ms"),
                    "model_peak_mb": r["model_peak_mb"], "model_weights_mb": r["model_weights_mb"],
                    "weight_mb": r.get("weight_mb"), "saved_mb": r.get("saved_in_forward_mb"),
                    "model_saved_mb": r.get("model_saved_in_forward_mb")}
            if cuda:
                item.update(measured_peak_mb=r.get("cuda_peak_mb"), measured_step_mb=r.get("cuda_delta_mb"))
            else:
                item.update(measured_peak_mb=r.get("peak_rss_mb"), measured_step_mb=r.get("rss_delta_mb"))
            item["model_step_mb"] = r["model_peak_mb"] - r["model_weights_mb"]
            if item["measured_step_mb"]:
                item["step_ratio"] = item["measured_step_mb"] / item["model_step_mb"]
            if r.get("tensor_step_peak_mb") is not None and r.get("model_step_peak_mb"):
                item.update(tensor_step_mb=r["tensor_step_peak_mb"], model_tensor_step_mb=r["model_step_peak_mb"],
                            tensor_ratio=r["tensor_step_peak_mb"] / r["model_step_peak_mb"])
            if item["saved_mb"]:
                item["saved_ratio"] = item["saved_mb"] / item["model_saved_mb"]
            out.append(item)
    return out


def history(preset: str = "pi0", *, views: int = 2, frames: Sequence[int] = (1, 2, 4, 8),
            overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    cfg = bench_config(preset, mode="contextvla", frames=8, views=views, compress_layer=2, **(overrides or {}))
    peak, act = {}, {}
    for regime, ck in (("lora", True), ("lora", False), ("lora-frozen-vision", True), ("lora-frozen-vision", False),
                       ("expert-only", False)):
        name = f"{regime}{'+ckpt' if ck else ''}"
        kw = dict(frames=frames, regime=regime, checkpointing=ck, precision="bf16", device="cuda")
        peak[name] = history_curve(cfg, **kw)
        act[name] = history_curve(cfg, key="activations", **kw)
    return {"frames": list(frames), "gpu_bf16_batch1_peak_gb": peak, "gpu_bf16_batch1_activations_gb": act}


def plot(result: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    hist = result["history"]
    frames = hist["frames"]
    measured = [m for m in result["measured"] if m["file"].startswith("pi0") and not m["overrides"]
                and m["row"].startswith("lora-frozen-vision/") and m["row"].endswith("+ckpt")]
    panels = 3 if measured else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.6 * panels, 4.6), squeeze=False)
    colors = {"lora+ckpt": "#1f77b4", "lora": "#ff7f0e", "lora-frozen-vision+ckpt": "#2ca02c",
              "lora-frozen-vision": "#d62728", "expert-only": "#9467bd"}
    for ax, key, title in ((axes[0][0], "gpu_bf16_batch1_peak_gb", "peak"),
                           (axes[0][1], "gpu_bf16_batch1_activations_gb", "activations saved for backward")):
        for name, curves in hist[key].items():
            for mode, style in (("full", "--"), ("contextvla", "-")):
                ax.plot(frames, curves[mode], style, marker="o", color=colors.get(name), label=f"{name}, {mode}")
        if title == "peak":
            ax.axhline(result["budget_gb"], color="grey", lw=0.8)
            ax.annotate(f"{result['budget_gb']:.0f} GB", (frames[-1], result["budget_gb"]), color="grey", fontsize=8,
                        ha="right", va="bottom")
        ax.set_xscale("log", base=2)
        ax.set_xticks(frames, [str(f) for f in frames])
        ax.set_xlabel("frames (current included; 1 = single)")
        ax.set_ylabel("GiB (model)")
        ax.set_title(f"pi0, GPU bf16, batch 1: {title} (model)\ndashed: full (all frames, all blocks); "
                     "solid: ContextVLA n=2", fontsize=9)
    axes[0][0].legend(fontsize=7, loc="upper left")
    if measured:
        ax = axes[0][2]
        for mode, style in (("full", "--"), ("contextvla-n2", "-")):
            pts = sorted(((m["frames"], m) for m in measured if f"/{mode}+" in m["row"]), key=lambda p: p[0])
            single = [m for m in result["measured"] if m["file"].startswith("pi0") and not m["overrides"]
                      and m["row"] == "lora-frozen-vision/single+ckpt"]
            pts = ([(1, single[0])] if single else []) + pts
            if pts:
                xs = [p[0] for p in pts]
                series = [("tensor_step_mb", "live tensors", "#2ca02c", "o"),
                          ("model_tensor_step_mb", "model", "black", "x"),
                          ("measured_step_mb", "RSS growth", "#bbbbbb", "s")]
                for key, label, color, marker in series:
                    if all(p[1].get(key) is not None for p in pts):
                        ax.plot(xs, [p[1][key] / 1024 for p in pts], style, marker=marker, color=color,
                                label=f"{label}, {mode}")
        ax.set_xscale("log", base=2)
        ax.set_xticks(frames, [str(f) for f in frames])
        ax.set_xlabel("frames (current included; 1 = single)")
        ax.set_ylabel("GiB the step adds")
        ax.set_title("pi0 dims on this CPU (measured): LoRA, frozen SigLIP,\ncheckpointing, batch 1", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_memory(preset: str = "pi0", *, measured: Sequence[str | Path] = (), frames: int = 8, views: int = 2,
               budget_gb: float = 22.0, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    result = {"benchmark": "memory", "preset": preset, "frames": frames, "views": views, "budget_gb": budget_gb,
              "note": "GPU rows: the analytic model (bench/memory_model.py), bf16 autocast, AdamW; measured rows: "
                      "`contextvla bench train` JSON files",
              "gpu_table": gpu_table(preset, frames=frames, views=views, budget_gb=budget_gb, overrides=overrides),
              "measured": compare(measured), "history": history(preset, views=views, overrides=overrides)}
    check = {}
    for key in ("tensor_ratio", "step_ratio", "saved_ratio"):
        vals = [m[key] for m in result["measured"] if m.get(key)]
        if vals:
            check.update({f"{key}_rows": len(vals), f"{key}_min": min(vals), f"{key}_max": max(vals)})
    if check:
        result["model_check"] = check
    return result


def format_table(result: dict[str, Any]) -> str:
    lines = [f"pi0 fine-tuning memory, GPU bf16 (model), {result['frames']} frames x {result['views']} views; "
             f"peak GiB at batch 1 / 4; largest batch within {result['budget_gb']:.0f} GB",
             "| regime | mode | ckpt | trainable | weights | AdamW | activations (b1) | peak b1 | peak b4 "
             "| max batch |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["gpu_table"]:
        lines.append(f"| {r['regime']} | {r['mode']} | {'on' if r['checkpointing'] else 'off'} | "
                     f"{r['trainable'] / 1e6:.0f}M | {r['weights_gb']:.1f} | {r['optimizer_gb']:.1f} | "
                     f"{r['activations_gb']:.1f} | {r['peak_gb_b1']:.1f} | {r['peak_gb_b4']:.1f} | "
                     f"{r['max_batch_within_budget']} |")
    if result["measured"]:
        lines += ["", "measured vs model, GiB the step adds: live tensors (what a GPU allocator provides) and, "
                  "on a CPU, peak RSS growth; saved = bytes autograd saved",
                  "| file | row | frames | ms/step | tensors | model | ratio | RSS growth | model | ratio | saved | "
                  "model saved | ratio |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m in result["measured"]:
            def g(key: str, m: dict = m) -> str:
                return "" if m.get(key) is None else f"{m[key] / 1024:.2f}"

            lines.append(f"| {m['file']} | {m['row']} | {m['frames']} | {m['median_ms'] or float('nan'):.0f} | "
                         f"{g('tensor_step_mb')} | {g('model_tensor_step_mb')} | "
                         f"{m.get('tensor_ratio', math.nan):.2f} | "
                         f"{g('measured_step_mb')} | {g('model_step_mb')} | {m.get('step_ratio', math.nan):.2f} | "
                         f"{g('saved_mb')} | {g('model_saved_mb')} | {m.get('saved_ratio', math.nan):.3f} |")
    return "\n".join(lines)


def write_outputs(result: dict[str, Any], out: str | Path) -> tuple[Path, Path]:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return out, plot(result, out.with_suffix(".png"))
