"""The real-time grid: policies x strategies x delays (``contextvla eval --strategy ... --delay-steps
...`` with several values). One :func:`~contextvla.eval.compare.compare` per cell, so every cell has
its ``comparison.md`` with paired McNemar tests; writes ``realtime.md``, ``realtime.json`` and
``realtime.png`` (success and switch jumps against the delay). The strategies and delays themselves
are ``eval/realtime.py``'s.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .compare import compare, save_figure
from .realtime import STRATEGIES
from .results import _jsonable


def cell_label(strategy: str, delay: int | str) -> str:
    return "sync" if strategy == "sync" else f"{strategy}-d{delay}"


def realtime_grid(policies: Sequence[Any], env: Any, *, strategies: Sequence[str], delays: Sequence[int | str],
                  out_dir: str | Path, names: Sequence[str] | None = None, **eval_kwargs: Any) -> list[dict[str, Any]]:
    """Every policy under every strategy and delay (``sync`` once), on the same episode seeds."""
    out = Path(out_dir)
    cells: list[dict[str, Any]] = []
    for strategy in strategies:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        for d in ([0] if strategy == "sync" else delays):
            label = cell_label(strategy, d)
            results = compare(policies, env, out_dir=out / label, names=names, strategy=strategy, delay_steps=d,
                              **eval_kwargs)
            for r in results:
                s = r.summary()
                cells.append({"policy": r.policy, "strategy": strategy, "cell": label,
                              "delay_steps": s["realtime"]["delay_steps"], "delay_auto": s["realtime"]["delay_auto"],
                              "dir": f"{label}/{Path(r.out_dir).name}" if r.out_dir else None, "summary": s})
    write_grid(cells, out)
    return cells


def _cell_order(c: Mapping[str, Any]) -> tuple[int, int, bool]:
    """Sort key of a grid cell within one policy: strategy, delay, then explicit before ``auto``
    (two cells can share a delay when ``auto`` measures an explicit one)."""
    return STRATEGIES.index(c["strategy"]), int(c["delay_steps"]), bool(c.get("delay_auto"))


def grid_table(cells: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| policy | strategy | delay (steps) | success | partial | switch jump mean / max | step jump mean "
             "| jerk mean | held steps / episode | ms per chunk |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in sorted(cells, key=lambda c: (c["policy"], *_cell_order(c))):
        s = c["summary"]
        su, pa, sm, rt, rep = s["success"], s["partial_success"], s["smoothness"] or {}, s["realtime"], \
            s["replan_latency_ms"]
        d = "-" if c["strategy"] == "sync" else str(c["delay_steps"]) + (" (auto)" if c.get("delay_auto") else "")
        lines.append(
            f"| {c['policy']} | {c['strategy']} | {d} | {su['k']}/{su['n']} | {pa['k']}/{pa['n']} "
            f"| {_f(sm.get('switch_jump_mean'))} / {_f(sm.get('switch_jump_max'))} | {_f(sm.get('step_jump_mean'))} "
            f"| {_f(sm.get('jerk_mean'))} | {rt['starved_steps_mean']:.1f} "
            f"| {_f(rep['median_ms'], 1) if rep else '-'} |")
    return "\n".join(lines) + "\n"


def _f(x: Any, digits: int = 3) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def grid_plot(cells: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Success rate (95% Wilson interval) and mean switch jump against the delay, per policy and strategy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    policies = sorted({c["policy"] for c in cells})
    colors = {p: f"C{i}" for i, p in enumerate(policies)}
    styles = {"naive": ("--", "s"), "rtc": ("-", "o")}
    delays = sorted({int(c["delay_steps"]) for c in cells if c["strategy"] != "sync"}) or [0]
    for p in policies:
        for strategy in ("naive", "rtc"):
            # an "auto" delay can equal an explicit one: order by (delay, auto), never by the summaries
            pts = [(int(c["delay_steps"]), c["summary"]) for c in sorted(
                (c for c in cells if c["policy"] == p and c["strategy"] == strategy), key=_cell_order)]
            if not pts:
                continue
            ls, marker = styles[strategy]
            xs = [d for d, _ in pts]
            rates = np.array([100 * s["success"]["rate"] for _, s in pts])
            lo = rates - np.array([100 * s["success"]["ci95"][0] for _, s in pts])
            hi = np.array([100 * s["success"]["ci95"][1] for _, s in pts]) - rates
            axes[0].errorbar(xs, rates, yerr=[lo, hi], ls=ls, marker=marker, color=colors[p], capsize=3,
                             label=f"{p} {strategy}")
            jumps = [(s["smoothness"] or {}).get("switch_jump_mean") for _, s in pts]
            axes[1].plot(xs, [np.nan if j is None else j for j in jumps], ls=ls, marker=marker, color=colors[p],
                         label=f"{p} {strategy}")
        for c in cells:
            if c["policy"] == p and c["strategy"] == "sync":
                s = c["summary"]
                axes[0].hlines(100 * s["success"]["rate"], min(delays), max(delays), colors=colors[p], linestyles=":",
                               label=f"{p} sync")
                j = (s["smoothness"] or {}).get("switch_jump_mean")
                if j is not None:
                    axes[1].hlines(j, min(delays), max(delays), colors=colors[p], linestyles=":", label=f"{p} sync")
    axes[0].set_ylim(-3, 105)
    axes[0].set_ylabel("success (%)")
    axes[1].set_ylabel("mean $|a_t - a_{t-1}|$ at chunk switches\n(range-normalized)")
    for ax in axes:
        ax.set_xlabel("inference delay (control steps)")
        ax.set_xticks(delays)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left")
    task = cells[0]["summary"]["task"] if cells else ""
    n = cells[0]["summary"]["episodes"] if cells else 0
    fig.suptitle(title or f"{task}: {n} episodes per point, same seeds", fontsize=10)
    return save_figure(fig, path)


def write_grid(cells: Sequence[Mapping[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s0 = cells[0]["summary"] if cells else {}
    seeds = s0.get("seeds") or []
    header = (f"# {s0.get('task', '')} under inference delay: {s0.get('episodes', 0)} episodes per cell, seeds "
              f"{seeds[0] if seeds else ''}..{seeds[-1] if seeds else ''} (identical in every cell)\n\n"
              "Smoothness in range-normalized action units (eval/smoothness.py); held steps: steps that repeated the "
              "last action because the executing chunk ran out before the next one arrived.\n\n")
    (out / "realtime.md").write_text(header + grid_table(cells))
    (out / "realtime.json").write_text(json.dumps(_jsonable(list(cells)), indent=2) + "\n")
    png = grid_plot(cells, out / "realtime.png")
    return {"table": out / "realtime.md", "json": out / "realtime.json", "plot": png}
