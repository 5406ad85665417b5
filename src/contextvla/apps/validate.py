"""``contextvla validate``: does the small-scale recipe hold on tasks it was not tuned on?

The ``cpu-demo`` train preset (the quickstart's policy and settings, unchanged) on every built-in
task and camera setup: for each (task, setup) the whole demo pipeline (``demo.run``: generate,
train ContextVLA and single-frame, evaluate both from the start and with the handover check, on
the same seeds) into ``out/<task>/<setup>/``. The datasets are generated once per task with both
cameras (``out/data/<task>``); a ``front`` setup trains and evaluates policies that read the front
camera only. Then
``results.md`` / ``results.json`` (one row per task and setup: success, partial success and
handover success of both policies, exact McNemar p-values of ContextVLA vs single) and
``results.png``. Every cell resumes like the demo (finished stages are reused).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from . import demo

SETUPS = {"front+wrist": "front,wrist", "front": "front"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("outputs/validate"), help="output directory")
    p.add_argument("--tasks", default=",".join(demo.TASKS), help="comma-separated built-in tasks (default all)")
    p.add_argument("--setups", default=",".join(SETUPS), help=f"camera setups, comma-separated: {list(SETUPS)}")
    p.add_argument("--episodes", type=int, default=120, help="demonstrations per task")
    p.add_argument("--steps", type=int, default=2500, help="training steps per policy")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes per policy and check")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1, help="policies trained at once within a cell (as the demo)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per training process")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra train-config override for every run (changes the recipe: say so when reporting)")


def _split(text: str, known: Any, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in items if t not in known]
    if not items or unknown:
        raise ValueError(f"--{what} {text!r}: unknown {unknown or '(none given)'}; known: {list(known)}")
    return items


def run(args: argparse.Namespace) -> int:
    tasks, setups = _split(args.tasks, demo.TASKS, "tasks"), _split(args.setups, SETUPS, "setups")
    start = time.perf_counter()
    out: Path = args.out
    cells = []
    for task in tasks:
        for setup in setups:
            cell = out / task / setup
            print(f"=== validate: {task}, cameras {setup} -> {cell}")
            demo.run(argparse.Namespace(
                out=cell, data=out / "data" / task, task=task, cameras=SETUPS[setup], episodes=args.episodes,
                steps=args.steps, batch_size=args.batch_size, eval_episodes=args.eval_episodes, seed=args.seed,
                jobs=args.jobs, threads=args.threads, fresh=False, quick=False, overrides=list(args.overrides)))
            cells.append((task, setup, cell))
    table = write_results(out, cells, args, time.perf_counter() - start)
    print(table)
    return 0


def cell_row(task: str, setup: str, cell: Path) -> dict[str, Any]:
    """One row of the table from a finished cell's stored evaluations."""
    from ..eval.results import StoredResult
    from ..eval.stats import mcnemar_exact_p

    row: dict[str, Any] = {"task": task, "cameras": setup}
    for check in demo.CHECKS:
        res = {n: StoredResult.load(cell / "eval" / check / n / "results.json") for n in demo.RUNS}
        for name, r in res.items():
            s = r.summary()
            row[f"{name}_{check}"] = s["success"]
            if check == "rollout":
                row[f"{name}_partial"] = s["partial_success"]
        row[f"p_{check}"] = mcnemar_exact_p(res["contextvla"].successes, res["single"].successes)
    summary = json.loads((cell / "summary.json").read_text())
    row["train_min"] = {r["policy"]: r["train_min"] for r in summary["rows"]}
    return row


def _cell(r: dict) -> str:
    return f"{r['k']}/{r['n']}"


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else "<0.001"


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| task | cameras | ContextVLA success | single success | ContextVLA partial | single partial | "
             "p (success) | ContextVLA handover | single handover | p (handover) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['cameras']} | {_cell(r['contextvla_rollout'])} | {_cell(r['single_rollout'])} | "
            f"{_cell(r['contextvla_partial'])} | {_cell(r['single_partial'])} | {_p(r['p_rollout'])} | "
            f"{_cell(r['contextvla_handover'])} | {_cell(r['single_handover'])} | {_p(r['p_handover'])} |")
    return "\n".join(lines)


def write_results(out: Path, cells: list[tuple[str, str, Path]], args: argparse.Namespace, wall: float) -> str:
    rows = [cell_row(*c) for c in cells]
    table = markdown(rows)
    settings = (f"`cpu-demo` preset, {args.episodes} demonstrations per task, {args.steps} steps, batch "
                f"{args.batch_size}, {args.eval_episodes} evaluation episodes per policy and check (seeds from "
                f"{10_000 + args.seed})" + (f", overrides `{' '.join(args.overrides)}`" if args.overrides else ""))
    what = {t: f"success = {demo.TASKS[t].success}, partial = {demo.TASKS[t].partial}, handover from phase "
               f"`{demo.TASKS[t].handover_phase}`" for t in dict.fromkeys(r["task"] for r in rows)}
    md = (f"# contextvla validate\n\n{settings}.\n\n{table}\n\n"
          + "\n".join(f"- {t}: {w}" for t, w in what.items())
          + f"\n\nExact McNemar p-values: ContextVLA vs single on the same seeds. Wall time {wall / 60:.1f} min "
            "(cells reused from earlier invocations are not in it).\n")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(md)
    (out / "results.json").write_text(json.dumps({"rows": rows, "settings": settings, "wall_s": wall}, indent=2) + "\n")
    plot(rows, out / "results.png")
    return table


def plot(rows: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [f"{r['task']}\n{r['cameras']}" for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 2, figsize=(max(6, 1.4 * len(rows) + 2), 3.6), dpi=120, sharey=True)
    for ax, check, title in ((axes[0], "rollout", "success from the start"), (axes[1], "handover", "handover success")):
        for off, name, color in ((-0.2, "contextvla", "#2b6cb0"), (0.2, "single", "#c05621")):
            ax.bar(x + off, [100 * r[f"{name}_{check}"]["rate"] for r in rows], 0.38, label=name, color=color)
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_title(title)
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("success (%)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
