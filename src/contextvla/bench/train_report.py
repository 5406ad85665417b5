"""The report of ``contextvla bench train`` (``train_step.run_train``'s result): the speed and memory
ratios against the ``full`` row, the text table and the JSON + bar chart files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .common import bar_chart


def add_ratios(result: dict[str, Any]) -> None:
    """Speed and memory of every row against the ``full`` row of the same regime / checkpointing / batch."""
    mem_key = "cuda_delta_mb" if result["device"].startswith("cuda") else "rss_delta_mb"
    rows = result["rows"]
    ratios, targets = {}, {}
    for name, r in rows.items():
        parts = name.split("/")
        mode_part = parts[1] if len(parts) > 1 else parts[0]
        base = mode_part.split("+")[0]
        full_name = name.replace(base, "full", 1)
        ref = rows.get(full_name)
        if ref is None or not r.get("median_ms"):
            continue
        ratios[name] = {"speedup_vs_full": ref["median_ms"] / r["median_ms"]}
        if ref.get(mem_key) and r.get(mem_key):
            ratios[name]["memory_vs_full"] = r[mem_key] / ref[mem_key]
        if ref.get("tensor_step_peak_mb") and r.get("tensor_step_peak_mb"):
            ratios[name]["tensor_memory_vs_full"] = r["tensor_step_peak_mb"] / ref["tensor_step_peak_mb"]
        if base == "contextvla-n2":
            key = "n2_speedup_vs_full >= 3" if name == "contextvla-n2" else f"{name}: n2_speedup_vs_full >= 3"
            targets[key] = {"value": ratios[name]["speedup_vs_full"],
                                                        "met": ratios[name]["speedup_vs_full"] >= 3.0}
    if ratios:
        result["ratios"] = ratios
    if targets:
        result["targets"] = targets


def format_table(result: dict[str, Any]) -> str:
    cuda = result["device"].startswith("cuda")
    mem = "cuda_delta_mb" if cuda else "rss_delta_mb"
    peak = "cuda_peak_mb" if cuda else "peak_rss_mb"
    width = max([16] + [len(n) for n in result["rows"]])
    lines = [f"training step (zero_grad + forward + backward + AdamW): preset {result['preset']}, {result['frames']} "
             f"frames x {result['views']} views, batch {result['batch']}, {result['device']} {result['dtype']}, "
             f"{result['threads']} threads, median of {result['steps']} ({result['timing']})",
             f"  {'row':<{width}} {'median ms':>10} {'vs full':>8} {'peak MB':>9} {'delta MB':>9} {'tensor MB':>9} "
             f"{'model MB':>9} {'saved MB':>9} {'model saved':>11}"]
    for name, r in result["rows"].items():
        sp = result.get("ratios", {}).get(name, {}).get("speedup_vs_full")

        def num(key: str, fmt: str = ".0f", r: dict = r) -> str:
            return "" if r.get(key) is None else format(r[key], fmt)

        lines.append(f"  {name:<{width}} {num('median_ms', '.1f'):>10} {'' if sp is None else f'{sp:.2f}x':>8} "
                     f"{num(peak):>9} {num(mem):>9} {num('tensor_peak_mb'):>9} {num('model_peak_mb'):>9} "
                     f"{num('saved_in_forward_mb'):>9} "
                     f"{num('model_saved_in_forward_mb'):>11}")
    for name, why in result["skipped"].items():
        lines.append(f"  {name:<{width}} skipped: {why}")
    for name, t in result.get("targets", {}).items():
        lines.append(f"  target {name}: {t['value']:.2f} ({'met' if t['met'] else 'MISSED'})")
    return "\n".join(lines)


def write_outputs(result: dict[str, Any], out: str | Path) -> tuple[Path, Path | None]:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if not result["rows"]:
        return out, None
    cuda = result["device"].startswith("cuda")
    mem = "cuda_delta_mb" if cuda else "rss_delta_mb"
    names = list(result["rows"])
    png = bar_chart(out.with_suffix(".png"), f"train step, {result['preset']} batch {result['batch']} "
                    f"({result['device']} {result['dtype']}); median", names,
                    [result["rows"][k]["median_ms"] for k in names],
                    second={"title": "peak memory increase during training", "ylabel": "MB",
                            "values": [result["rows"][k].get(mem) for k in names]})
    return out, png
