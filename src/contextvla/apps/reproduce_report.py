"""The tables and plots of ``contextvla reproduce``, rendered from its ``results.json`` content alone.

``results`` (built by ``reproduce.collect``) names what to render: ``methods`` (the Table 4 rows,
with ``method_notes``), ``tasks`` and their ``partial`` success definitions, ``ablation`` (Table 7
rows on ``ablation_task``), ``history`` (frames, contextvla run, mem run rows on the same task), and
one record per run (``p_vs_single``, and for mem runs ``p_vs_contextvla``: exact McNemar p-values).
"""

from __future__ import annotations

import math
from pathlib import Path

from .experiments import rate_cell


def _cell(rec: dict | None, key: str = "success", ci: bool = False) -> str:
    if rec is None:
        return "-"
    if rec.get("skipped"):
        return "n/a"
    return rate_cell(rec[key], ci=ci) if key in rec else "-"


def _find(results: dict, task: str, name: str) -> dict | None:
    return next((r for r in results["runs"] if r["task"] == task and r["name"] == name), None)


def table4_markdown(results: dict) -> str:
    """Methods x tasks (+ average): success and partial success, ``k/n (rate%)``."""
    tasks = results["tasks"]
    lines = ["| method | " + " | ".join(tasks) + " | average |", "|---" * (len(tasks) + 2) + "|"]
    for m in results["methods"]:
        cells, rates = [], {"success": [], "partial_success": []}
        for t in tasks:
            rec = _find(results, t, m)
            cell = _cell(rec)
            if rec is not None and "success" in rec:
                cell += f"; partial {_cell(rec, 'partial_success')}"
                for k, values in rates.items():
                    values.append(rec[k]["rate"])
            cells.append(cell)
        if rates["success"]:
            avg = (f"{100 * sum(rates['success']) / len(rates['success']):.0f}%; partial "
                   f"{100 * sum(rates['partial_success']) / len(rates['partial_success']):.0f}%")
            avg += f" ({len(rates['success'])} of {len(tasks)} tasks)" if len(rates["success"]) < len(tasks) else ""
        else:
            avg = "-"
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {avg} |")
    return "\n".join(lines)


def table7_markdown(results: dict) -> str:
    """The ablation on pnp-twice: one row per (frames, n)."""
    lines = ["| frames | n | run | success | partial | train time | ms per inference call |",
             "|---|---|---|---|---|---|---|"]
    for row in results["ablation"]:
        rec = _find(results, results["ablation_task"], row["run"]) if row["run"] else None
        train = f"{rec['train_s'] / 60:.1f} min" if rec and rec.get("train_s") is not None else "-"
        ms = f"{rec['ms_per_call']:.1f}" if rec and rec.get("ms_per_call") is not None else "-"
        name = (row["run"] or "-") + (" (not trained: see below)" if rec and rec.get("skipped") else "")
        lines.append(f"| {row['frames']} | {row['n']} | {name} | {_cell(rec, ci=True)} | "
                     f"{_cell(rec, 'partial_success', ci=True)} | {train} | {ms} |")
    return "\n".join(lines)


def history_markdown(results: dict) -> str:
    """contextvla vs mem at each history length, on the ablation task."""
    lines = ["| frames | contextvla success | mem success | p (mem vs contextvla) | train time (contextvla / mem) "
             "| ms per call (contextvla / mem) |", "|---|---|---|---|---|---|"]

    def minutes(rec):
        return f"{rec['train_s'] / 60:.1f}" if rec and rec.get("train_s") is not None else "-"

    def ms(rec):
        return f"{rec['ms_per_call']:.1f}" if rec and rec.get("ms_per_call") is not None else "-"

    for row in results["history"]:
        ctx, mem = (_find(results, results["ablation_task"], row[k]) if row[k] else None for k in ("contextvla", "mem"))
        p = _p(mem["p_vs_contextvla"]) if mem and "p_vs_contextvla" in mem else "-"
        lines.append(f"| {row['frames']} | {_cell(ctx, ci=True)} | {_cell(mem, ci=True)} | {p} | "
                     f"{minutes(ctx)} / {minutes(mem)} min | {ms(ctx)} / {ms(mem)} |")
    return "\n".join(lines)


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else "<0.001"


def markdown(results: dict) -> str:
    b = results["budget"]
    s0, s1 = results["eval_seeds"]
    parts = [f"# contextvla reproduce --suite {results['suite']} (budget {b['name']})", "",
             f"Train preset `{b['preset']}`, {b['episodes']} scripted demonstrations per task, {b['steps']} steps, "
             f"batch {b['batch_size']}, {b['eval_episodes']} evaluation episodes per run (seeds {s0}..{s1}, the same "
             f"for every run of a task)" + (f", extra settings `{' '.join(results['extra_overrides'])}`"
                                           if results["extra_overrides"] else "") + ".", "",
             "## Table 4: success rate on the built-in tasks", "",
             "Each cell: success k/n (rate); partial success k/n (rate). Average: mean rate over the tasks.", "",
             table4_markdown(results), "",
             "Rows: " + "; ".join(f"`{m}`: {results['method_notes'][m]}" for m in results["methods"]) + ".", "",
             "Partial success: " + "; ".join(f"{t}: {results['partial'].get(t, 'as the task defines it')}"
                                            for t in results["tasks"]) + "."]
    pvals = [f"{r['task']} {r['name']} {_p(r['p_vs_single'])}" for r in results["runs"] if "p_vs_single" in r]
    if pvals:
        parts += ["", "Exact McNemar p-value of the success outcomes vs `single` (paired seeds): "
                  + ", ".join(pvals) + "."]
    rivals = [f"{r['task']} {r['name']} {_p(r['p_vs_contextvla'])}" for r in results["runs"] if "p_vs_contextvla" in r]
    if rivals:
        parts += ["", "Exact McNemar p-value of `mem` vs `contextvla` with the same frames (paired seeds): "
                  + ", ".join(rivals) + "."]
    if results["ablation"]:
        parts += ["", f"## Table 7: ablation on {results['ablation_task']}", "",
                  ("ContextVLA with 2 / 4 / 8 frames (n = 2) and with the context token at block n = 1 / 2 / 3 / 4 "
                   "(8 frames); success and partial success with 95% Wilson intervals; train time of the run; "
                   "median ms per inference call (a call that computes a new action chunk)."), "",
                  table7_markdown(results)]
    if results.get("history"):
        parts += ["", f"## History length on {results['ablation_task']}: contextvla vs mem", "",
                  ("The same frames (at the preset's stride) given to the policy two ways: ContextVLA (n = 2, "
                   "through the VLM's first blocks, one context token) and MEM-style video memory (through the "
                   "vision tower, only the current frame's tokens to the VLM). Success with 95% Wilson intervals, "
                   "exact McNemar p of mem vs contextvla on the paired seeds, train time, median ms per inference "
                   "call (uncached: every frame recomputed per call)."), "",
                  history_markdown(results)]
    skipped = [f"- {r['task']} {r['name']}: {r['skipped']}" for r in results["runs"] if r.get("skipped")]
    if skipped:
        parts += ["", "Not trained (the budget's policy cannot build them):", "", *skipped]
    parts += ["", (f"Wall time of this invocation {results['wall_s'] / 60:.1f} min (stages reused from earlier "
                   f"invocations are not in it); training {results['train_s_total'] / 60:.1f} min and evaluation "
                   f"{results['eval_s_total'] / 60:.1f} min summed over the runs."), "",
              (f"Plots: `table4.png`{', `table7.png`' if results['ablation'] else ''}"
               f"{', `history.png`' if results.get('history') else ''}, `training_curves_<task>.png`; "
               "per task: `eval/<task>/comparison.md` (and `.png`).")]
    return "\n".join(parts) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_table4(results: dict, path: Path) -> Path:
    """Grouped bars per task: one bar per method, success (top) and partial success (bottom), 95% CI."""
    import numpy as np

    plt = _plt()
    tasks, methods = results["tasks"], results["methods"]
    x, width = np.arange(len(tasks)), 0.8 / len(methods)
    fig, axes = plt.subplots(2, 1, figsize=(max(6, 1.8 * len(tasks) + 2), 6), sharex=True)
    for ax, key, label in zip(axes, ("success", "partial_success"), ("success (%)", "partial success (%)")):
        for i, m in enumerate(methods):
            recs = [_find(results, t, m) for t in tasks]
            vals = [r[key] if r and key in r else None for r in recs]
            rate = [100 * v["rate"] if v else math.nan for v in vals]
            err = [[100 * (v["rate"] - v["ci95"][0]) if v else 0 for v in vals],
                   [100 * (v["ci95"][1] - v["rate"]) if v else 0 for v in vals]]
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, rate, width, yerr=err, capsize=3, label=m,
                   error_kw={"elinewidth": 1, "ecolor": "#333"})
        ax.set_ylabel(label)
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8, ncol=len(methods), loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.suptitle(f"{results['suite']} ({results['budget']['name']} budget): 95% Wilson intervals")
    axes[1].set_xticks(x, tasks)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_table7(results: dict, path: Path) -> Path:
    """The ablation: success / partial success (and ms per call, right axis) against frames and against n."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, (xkey, fixed, xlabel) in zip(axes, (("frames", ("n", 2), "frames (n = 2)"),
                                                 ("n", ("frames", 8), "n: context token at block (8 frames)"))):
        rows = [r for r in results["ablation"] if r[fixed[0]] == fixed[1]]
        recs = [_find(results, results["ablation_task"], r["run"]) if r["run"] else None for r in rows]
        xs = [r[xkey] for r in rows]
        for key, style in (("success", "o-"), ("partial_success", "s--")):
            ax.plot(xs, [100 * r[key]["rate"] if r and key in r else math.nan for r in recs], style,
                    label=key.replace("_", " "))
        twin = ax.twinx()
        twin.plot(xs, [r.get("ms_per_call") if r and r.get("ms_per_call") is not None else math.nan for r in recs],
                  "^:", color="#888", label="ms per call (right)")
        twin.set_ylabel("ms per inference call", color="#666")
        handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
        ax.set_xticks(xs)
        ax.set_xlabel(xlabel)
        ax.set_ylim(0, 105)
        ax.set_ylabel("rate (%)")
        ax.grid(alpha=0.3)
    axes[0].legend(handles=handles, fontsize=8, loc="upper left")
    fig.suptitle(f"ablation on {results['ablation_task']} ({results['budget']['name']} budget)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_history(results: dict, path: Path) -> Path:
    """Success (95% CI) of contextvla and mem against the number of frames; ms per call on the right axis."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    twin = ax.twinx()
    xs = [row["frames"] for row in results["history"]]
    for method, style in (("contextvla", "o-"), ("mem", "s-")):
        recs = [_find(results, results["ablation_task"], row[method]) if row[method] else None
                for row in results["history"]]
        rate = [100 * r["success"]["rate"] if r and "success" in r else math.nan for r in recs]
        err = [[100 * (r["success"]["rate"] - r["success"]["ci95"][0]) if r and "success" in r else 0 for r in recs],
               [100 * (r["success"]["ci95"][1] - r["success"]["rate"]) if r and "success" in r else 0 for r in recs]]
        line = ax.errorbar(xs, rate, yerr=err, fmt=style, capsize=3, label=f"{method} success")
        twin.plot(xs, [r.get("ms_per_call") if r and r.get("ms_per_call") is not None else math.nan for r in recs],
                  ":", marker=style[0], color=line[0].get_color(), alpha=0.6, label=f"{method} ms per call")
    ax.set_xticks(xs)
    ax.set_xlabel("frames (history + current)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    twin.set_ylabel("ms per inference call (uncached)", color="#666")
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(handles=handles, fontsize=7, loc="lower right")
    ax.set_title(f"history length on {results['ablation_task']} ({results['budget']['name']} budget)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
