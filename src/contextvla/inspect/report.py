"""What ``contextvla inspect`` prints and draws, both from the ``inspect.json`` dict alone.

- :func:`summary_text`: a few lines for people (the attention on ``m`` averaged over heads per
  block with the uniform share next to it and their ratio, the probe's test accuracies next to the
  majority baseline, the success with ``m`` unattendable).
- :func:`plot`: ``inspect.png``: one panel per query kind (current frame, text, action expert)
  with a bar per head for each block >= n, the uniform share as a black tick over each block and
  the heads' mean as a multiple of it ("x1.02"), and a probe panel (accuracy and balanced accuracy
  per feature; the majority baseline dashed).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

KIND_TITLES = {"current": "current-frame queries", "text": "text queries", "action": "action-expert queries"}
FEATURE_TITLES = {"m": "m (block n)", "current_block_n": "current frame\n(block n)",
                  "current_last_block": "current frame\n(last block)"}


def head_mean(report: Mapping[str, Any], block: str, kind: str) -> tuple[float | None, float | None]:
    """(mean over heads of the mass on m, uniform share) for one block and query kind."""
    heads = report["attention"][block]
    vals = [h[kind] for h in heads.values() if h[kind] is not None]
    uni = next((h[f"uniform_{kind}"] for h in heads.values() if h[f"uniform_{kind}"] is not None), None)
    return (float(np.mean(vals)) if vals else None), uni


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def summary_text(report: Mapping[str, Any]) -> str:
    w = report["windows"]
    lines = [f"contextvla inspect: {report['policy']} on {report['task']} (mode {report['mode']}, m from block "
             f"{report['compress_layer']} of {report['num_layers']}, {report['num_frames']} frames, stride "
             f"{report['frame_stride']}, {report['action_head']} head)",
             f"  {report['episodes']} expert episodes from seed {report['seed']}, a window every {report['every']} "
             f"steps: {w['traced']} traced, {w['without_past']} without a valid past frame (left out)",
             "attention on m, mean over heads [uniform share] (x uniform):"]
    for block in report["attention"]:
        parts = []
        for kind in ("current", "text", "action"):
            mass, uni = head_mean(report, block, kind)
            if mass is None:
                continue
            ratio = f" x{mass / uni:.2f}" if uni else ""
            parts.append(f"{kind} {_fmt(mass)} [{_fmt(uni)}]{ratio}")
        lines.append(f"  block {block}: " + ("  ".join(parts) if parts else "nothing measured"))
    pr = report["probe"]
    lines.append(f"probe of the phase ({pr['label']['description']}); train/test by episode, test class counts "
                 f"{pr['label']['test_counts']}:")
    for name, r in pr["features"].items():
        lines.append(f"  {name:<19} accuracy {_fmt(r['accuracy'], 2)}  balanced {_fmt(r['balanced_accuracy'], 2)}  "
                     f"(majority {_fmt(r['majority'], 2)}, balanced {_fmt(r['majority_balanced'], 2)}; "
                     f"n_train {r['n_train']}, n_test {r['n_test']})")
    d = report.get("drop_eval")
    if d:
        a, b = d["as_is"]["success"], d["drop"]["success"]
        lines.append(f"success with m unattendable (mode=drop), {d['episodes']} episodes from seed {d['seed']}: "
                     f"as-is {a['k']}/{a['n']}, drop {b['k']}/{b['n']}, exact McNemar p = {d['mcnemar_p']:.3g}")
    return "\n".join(lines)


def _attention_panel(ax: Any, report: Mapping[str, Any], kind: str) -> None:
    blocks = list(report["attention"])
    heads = sorted({h for b in blocks for h, row in report["attention"][b].items() if row[kind] is not None}, key=int)
    ax.set_title(KIND_TITLES[kind], fontsize=9)
    if not heads:
        ax.text(0.5, 0.5, "not measured\n(no per-layer action attention)" if kind == "action" else "not measured",
                ha="center", va="center", transform=ax.transAxes, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        return
    x = np.arange(len(blocks))
    width = 0.8 / len(heads)
    for j, head in enumerate(heads):
        vals = [report["attention"][b][head][kind] or 0.0 for b in blocks]
        ax.bar(x - 0.4 + width * (j + 0.5), vals, width, label=f"head {head}")
    top = max([row[kind] or 0.0 for b in blocks for row in report["attention"][b].values()] + [1e-12])
    for i, b in enumerate(blocks):
        mass, uni = head_mean(report, b, kind)
        if uni is not None:
            ax.hlines(uni, i - 0.45, i + 0.45, colors="black", linewidth=1.5,
                      label="uniform share" if i == 0 else None)
            top = max(top, uni)
            if mass is not None and uni > 0:  # the heads' mean as a multiple of the uniform share
                ax.text(i, max(mass, uni), f"x{mass / uni:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set_ylim(0, 1.45 * top)
    ax.set_xticks(x, [f"block {b}" for b in blocks], fontsize=8)
    ax.set_ylabel("attention probability on m", fontsize=8)
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", ncol=min(4, len(heads) + 1))


def _probe_panel(ax: Any, report: Mapping[str, Any]) -> None:
    feats = report["probe"]["features"]
    names = list(feats)
    x = np.arange(len(names))
    for off, key, label, color in ((-0.2, "accuracy", "accuracy", "#2b6cb0"),
                                   (0.2, "balanced_accuracy", "balanced accuracy", "#9ac1e8")):
        ax.bar(x + off, [feats[n][key] or 0.0 for n in names], 0.38, label=label, color=color)
    base = next((f for f in feats.values() if f["majority"] is not None), None)
    if base is not None:
        ax.axhline(base["majority"], color="#2b6cb0", linestyle="--", linewidth=1, label="majority class")
        ax.axhline(base["majority_balanced"], color="#6b9ccc", linestyle=":", linewidth=1,
                   label="majority class (balanced)")
    n = next(iter(feats.values()))
    ax.set_xticks(x, [FEATURE_TITLES.get(k, k) for k in names], fontsize=8)
    ax.set_ylim(0, 1.3)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("test accuracy", fontsize=8)
    ax.set_title(f"linear probe of the phase (test episodes; n_train {n['n_train']}, n_test {n['n_test']})",
                 fontsize=9)
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", ncol=2)


def plot(report: Mapping[str, Any], path: str | Path) -> Path:
    """Draw ``inspect.png`` from the report dict (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from contextvla.eval.compare import save_figure

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), dpi=110)
    for ax, kind in zip(axes.flat, ("current", "text", "action")):
        _attention_panel(ax, report, kind)
    _probe_panel(axes[1, 1], report)
    name = "/".join(Path(str(report["policy"])).parts[-2:])  # e.g. runs/ctx/final -> ctx/final
    title = (f"{report['task']}: what the context token m carries ({name}, "
             f"m in blocks {report['compress_layer']}..{report['num_layers'] - 1}, {report['episodes']} episodes)")
    d = report.get("drop_eval")
    if d:
        a, b = d["as_is"]["success"], d["drop"]["success"]
        title += (f"\nsuccess as-is {a['k']}/{a['n']} vs m unattendable (drop) {b['k']}/{b['n']}, "
                  f"McNemar p = {d['mcnemar_p']:.3g}")
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)
