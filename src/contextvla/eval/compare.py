"""Comparison mode: several policies on the same task and the same episode seeds -> one table + chart.

    results = compare(["expert", "random", "runs/ctx/checkpoint"], "pnp-twice", episodes=20, out_dir="outputs/cmp")

Each policy is evaluated with :func:`contextvla.eval.harness.evaluate` into ``out_dir/<name>/``
(its own results.json, episodes.csv, videos); the env is created once and reused (LIBERO env
creation alone takes 6-18 s). Then ``out_dir`` gets:

- ``comparison.md``: one Markdown table (success and partial success with 95% Wilson intervals,
  mean length, latency, smoothness at chunk switches (``eval/smoothness.py``), and an exact
  McNemar p-value against the first policy -- valid because the episodes are paired by seed);
- ``comparison.png``: grouped bars (success, partial success) with the intervals as error bars;
- ``comparison.json``: the summaries.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .build import build_env
from .envs import cameras_for_policies
from .harness import EvalResult, _jsonable, evaluate
from .stats import mcnemar_exact_p


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "policy"


def _unique(names: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        if n in seen:
            seen[n] += 1
            out.append(f"{n}-{seen[n]}")
        else:
            seen[n] = 0
            out.append(n)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def markdown_table(results: Sequence[EvalResult]) -> str:
    """The comparison table (one row per policy; McNemar p-values vs the first row)."""
    lines = ["| policy | success | 95% CI | partial | 95% CI | mean length | latency median / p90 (ms) "
             "| chunk latency median (ms) | switch jump mean / max | jerk mean | p vs first |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    base = results[0] if results else None
    for r in results:
        s = r.summary()
        su, pa, lat, rep = s["success"], s["partial_success"], s["latency_ms"], s["replan_latency_ms"]
        if r is base:
            p = "-"
        elif len(base.successes) == len(r.successes):
            p = _p(mcnemar_exact_p(base.successes, r.successes))
        else:
            p = "n/a"
        chunk = f"{rep['median_ms']:.1f}" if rep else "-"
        sm = s.get("smoothness") or {}
        lines.append(
            f"| {r.policy} | {su['k']}/{su['n']} ({_pct(su['rate'])}) | {_pct(su['ci95'][0])}-{_pct(su['ci95'][1])} "
            f"| {pa['k']}/{pa['n']} ({_pct(pa['rate'])}) | {_pct(pa['ci95'][0])}-{_pct(pa['ci95'][1])} "
            f"| {s['mean_length']:.1f} | {lat['median_ms']:.2f} / {lat['p90_ms']:.2f} | {chunk} "
            f"| {_num(sm.get('switch_jump_mean'))} / {_num(sm.get('switch_jump_max'))} | {_num(sm.get('jerk_mean'))} "
            f"| {p} |")
    return "\n".join(lines) + "\n"


def _num(x: Any) -> str:
    return "-" if x is None or x != x else f"{x:.3f}"


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else "<0.001"


def bar_chart(results: Sequence[EvalResult], path: str | Path, title: str | None = None) -> Path:
    """Grouped bars: success and partial success per policy, with 95% Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r.policy for r in results]
    x = np.arange(len(results))
    width = 0.38
    fig, ax = plt.subplots(figsize=(max(4.5, 1.3 * len(results) + 2), 3.8), dpi=120)
    for off, key, label, color in ((-width / 2, "success", "success", "#2b6cb0"),
                                   (width / 2, "partial_success", "partial success", "#9ac1e8")):
        rates, lo, hi = [], [], []
        for r in results:
            s = r.summary()[key]
            rates.append(100 * s["rate"])
            lo.append(100 * (s["rate"] - s["ci95"][0]))
            hi.append(100 * (s["ci95"][1] - s["rate"]))
        ax.bar(x + off, rates, width, yerr=[lo, hi], capsize=4, label=label, color=color,
               error_kw={"elinewidth": 1, "ecolor": "#333"})
    n = len(results[0].episodes) if results else 0
    ax.set_xticks(x, names, rotation=15 if max((len(s) for s in names), default=0) > 12 else 0)
    ax.set_ylim(0, 105)
    ax.set_ylabel("rate (%)")
    ax.set_title(title or (f"{results[0].task}: {n} episodes, 95% Wilson CI" if results else ""))
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | Path) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure; the path written."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_comparison(results: Sequence[EvalResult], out_dir: str | Path) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results)
    n = len(results[0].episodes) if results else 0
    seeds = results[0].summary()["seeds"] if results else []
    header = (f"# {results[0].task if results else ''}: {len(results)} policies, {n} episodes each, "
              f"seeds {seeds[0] if seeds else ''}..{seeds[-1] if seeds else ''} (identical for every policy)\n\n")
    (out / "comparison.md").write_text(header + table)
    (out / "comparison.json").write_text(json.dumps(_jsonable([r.summary() for r in results]), indent=2) + "\n")
    png = bar_chart(results, out / "comparison.png")
    return {"table": out / "comparison.md", "chart": png, "json": out / "comparison.json"}


def compare(policies: Sequence[Any], env: Any, *, episodes: int = 20, seed: int = 0,
            out_dir: str | Path | None = None, names: Sequence[str] | None = None,
            env_kwargs: Mapping[str, Any] | None = None, task_name: str | None = None,
            **eval_kwargs: Any) -> list[EvalResult]:
    """Evaluate every policy on the same seeds; write the per-policy outputs and the comparison files.

    ``policies``: spec strings / policy objects / factories (see :func:`evaluate`). ``env``: a name,
    factory or instance, shared by all policies (created once). ``eval_kwargs`` go to :func:`evaluate`.
    """
    if not policies:
        raise ValueError("compare needs at least one policy")
    env_kwargs = cameras_for_policies(env, env_kwargs, policies, camera_map=eval_kwargs.get("camera_map"),
                                      policy_kwargs=eval_kwargs.get("policy_kwargs"))
    if eval_kwargs.get("workers", 1) > 1:
        shared = env  # workers build their own envs from the name/factory
        own = False
    else:
        shared, own = build_env(env, env_kwargs)
    task = task_name or (env if isinstance(env, str) else None)
    kw = dict(env_kwargs=env_kwargs) if shared is env and env_kwargs else {}
    out = Path(out_dir) if out_dir is not None else None
    results: list[EvalResult] = []
    try:
        for i, pol in enumerate(policies):
            results.append(evaluate(pol, shared, episodes=episodes, seed=seed,
                                    out_dir=out / f".policy{i}" if out is not None else None,
                                    policy_name=names[i] if names is not None else None, task_name=task,
                                    **kw, **eval_kwargs))
    finally:
        if own and hasattr(shared, "close"):
            shared.close()
    for r, label in zip(results, _unique([r.policy for r in results])):
        r.policy = label
    if out is not None:
        for i, r in enumerate(results):
            final = out / _slug(r.policy)
            if final.exists():
                shutil.rmtree(final)
            (out / f".policy{i}").rename(final)
            r.write(final)
        write_comparison(results, out)
    return results
