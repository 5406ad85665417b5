"""Evaluation under inference delay: the env keeps stepping while the policy computes.

Strategies (``evaluate(..., strategy=..., delay_steps=d)``, ``contextvla eval --strategy ...
--delay-steps d``):

- ``sync``: the world waits for every chunk (``select_action`` every step; today's harness);
- ``naive``: a chunk is requested every ``n_action_steps`` steps (or, with a delay longer than
  that, as soon as the previous one arrived); during the d steps it takes, the env executes the
  previous chunk's actions; then the new chunk takes over at its action d (its index 0 is the
  request's step). When the previous chunk runs out first, its last action is held;
- ``rtc``: the same schedule, the chunk computed with real-time chunking toward the previous
  chunk's left-over (``contextvla.heads.rtc``, flow and DiT heads).

The delay is simulated deterministically (``RealTimeRunner(threaded=False)``): the new chunk is
computed from the observation at request time and applied d steps later, the exact semantics of
a delay of d control steps, so results do not depend on the machine's speed. ``"auto"`` measures
the policy's chunk latency for that strategy (median of 5 calls after one warm-up, on the first
observation of the first episode) and converts it to steps at the env's fps, ceil(latency * fps);
the measured values are recorded in ``results.json`` (``realtime.delay_auto``).

:func:`realtime_grid` runs policies x strategies x delays (one :func:`compare` per cell, so
every cell has its ``comparison.md`` with paired McNemar tests) and writes ``realtime.md``,
``realtime.json`` and ``realtime.png`` (success and switch jumps against the delay).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

STRATEGIES = ("sync", "naive", "rtc")
AUTO_CALLS = 5


def simulated_delay_policy(policy: Any, strategy: str, delay_steps: int):
    """``policy`` (a ContextVLAPolicy or a StreamingPolicy) behind a deterministic simulated delay."""
    from ..inference.realtime import RealTimeRunner
    from ..inference.streaming import StreamingPolicy
    from ..policy import ContextVLAPolicy

    if isinstance(policy, RealTimeRunner):
        raise ValueError("the policy is already a RealTimeRunner: pass the checkpoint policy itself")
    if not isinstance(policy, (StreamingPolicy, ContextVLAPolicy)):
        raise ValueError(f"strategy {strategy!r} needs a checkpoint policy (ContextVLAPolicy or StreamingPolicy), "
                         f"got {type(policy).__name__}")
    return RealTimeRunner(policy, strategy=strategy, delay_steps=int(delay_steps), threaded=False)


def measure_latency_ms(policy: Any, env: Any, strategy: str, *, seed: int = 0, calls: int = AUTO_CALLS,
                       camera_map: Mapping[str, str] | None = None, resize: bool = False,
                       device: Any = None) -> float:
    """Median wall time of one chunk computation for ``strategy`` (after one warm-up call), on the
    first observation of the episode with ``seed``."""
    from .checks import _policy_cameras, to_policy_observation
    from .harness import seed_everything

    seed_everything(seed)
    obs, _ = env.reset(seed=seed)
    size = getattr(getattr(policy, "config", None), "image_size", None)
    pobs = to_policy_observation(obs, _policy_cameras(policy), dict(camera_map or {}),
                                 tuple(size) if (resize and size is not None) else None,
                                 device if device is not None else getattr(policy, "device", None))
    runner = simulated_delay_policy(policy, "naive" if strategy == "sync" else strategy, 0)
    try:
        with torch.inference_mode():
            for _ in range((calls + 1) * runner.execution_horizon):  # the same frame: only the time matters
                runner.select_action(pobs)
        return float(np.median([r["latency_ms"] for r in runner.requests[1:]]))
    finally:
        runner.close()


def resolve_delay(delay_steps: int | str, strategy: str, policy: Any, env: Any, *,
                  env_kwargs: Mapping[str, Any] | None = None, device: Any = None,
                  policy_kwargs: Mapping[str, Any] | None = None, seed: int = 0,
                  camera_map: Mapping[str, str] | None = None, resize: bool = False
                  ) -> tuple[int, dict[str, Any] | None]:
    """(delay in control steps, the measurement behind ``"auto"`` or None)."""
    if delay_steps == "auto":
        from .harness import _build_env, _build_policy

        e, own = _build_env(env, env_kwargs)
        try:
            p, _ = _build_policy(policy, e, device, policy_kwargs)
            fps = float(getattr(e, "fps", None) or 0)
            if fps <= 0:
                raise ValueError("delay 'auto' needs the env's fps (env.fps) to convert latency to control steps")
            ms = measure_latency_ms(p, e, strategy, seed=seed, camera_map=camera_map, resize=resize, device=device)
        finally:
            if own and hasattr(e, "close"):
                e.close()
        d = int(math.ceil(ms / 1e3 * fps - 1e-9))
        info = {"latency_ms": ms, "fps": fps, "delay_steps": d, "calls": AUTO_CALLS}
        return (0 if strategy == "sync" else d), info
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 0:
        raise ValueError(f"delay_steps must be an int >= 0 or 'auto', got {delay_steps!r}")
    if strategy == "sync" and delay_steps:
        raise ValueError(f"strategy 'sync' waits for every chunk: delay_steps={delay_steps} does not apply "
                         "(use strategy 'naive' or 'rtc')")
    return int(delay_steps), None


# ----------------------------------------------------------------------------------------------
# the grid: policies x strategies x delays
# ----------------------------------------------------------------------------------------------
def cell_label(strategy: str, delay: int | str) -> str:
    return "sync" if strategy == "sync" else f"{strategy}-d{delay}"


def realtime_grid(policies: Sequence[Any], env: Any, *, strategies: Sequence[str], delays: Sequence[int | str],
                  out_dir: str | Path, names: Sequence[str] | None = None, **eval_kwargs: Any) -> list[dict[str, Any]]:
    """Every policy under every strategy and delay (``sync`` once), on the same episode seeds."""
    from .compare import compare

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
    from .compare import save_figure

    return save_figure(fig, path)


def write_grid(cells: Sequence[Mapping[str, Any]], out_dir: str | Path) -> dict[str, Path]:
    from .results import _jsonable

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
