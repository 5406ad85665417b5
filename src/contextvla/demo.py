"""``contextvla demo``: ContextVLA against a single-frame policy on the built-in ``pnp-twice`` task.

What it does, on a CPU, from nothing:

1. generates scripted demonstrations of ``pnp-twice`` (LeRobot v3 dataset, reused if present);
2. trains two ``demo``-preset policies with identical settings side by side (one process and one
   CPU thread each): ContextVLA (8 frames at stride 2, context token at block 2) and
   single-frame (mode ``single``);
3. evaluates both on the same seeds, and again with the handover check (the scripted expert does
   the first grasp, then the policy: a memoryless policy cannot know where the cube came from);
4. prints one table (success, partial success, latency per policy call, train time) and writes
   ``summary.json``/``summary.md``, bar charts, the two training curves and one rollout mp4 per
   policy into ``--out``.

Every number comes from this run. ``--quick`` instead runs the core API on the ``tiny`` preset in
seconds (no simulator). Each stage is skipped when its output already exists, so an interrupted
demo resumes where it stopped (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

TASK = "pnp-twice"
HANDOVER_PHASE = "carry_to_b"  # the expert has grasped the cube on A and starts carrying it to B
RUNS = {"contextvla": ["policy.mode=contextvla"], "single": ["policy.mode=single"]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output directory")
    p.add_argument("--episodes", type=int, default=120, help="demonstrations to generate")
    p.add_argument("--steps", type=int, default=3000, help="training steps per policy")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes per policy and check")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="delete --out first")
    p.add_argument("--quick", action="store_true", help="only the core API on the tiny preset (seconds)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra train-config override for both runs, e.g. policy.compress_layer=1")


def run(args: argparse.Namespace) -> int:
    if args.quick:
        return quick(args)
    start = time.perf_counter()
    out: Path = args.out
    if args.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"contextvla demo: {TASK}, {args.episodes} demonstrations, {args.steps} steps x 2 policies, "
          f"{args.eval_episodes} evaluation episodes -> {out}")
    data = generate(out / "data" / TASK, args)
    timings = train_both(data, out / "runs", args)
    results = evaluate_all(out, args)
    summary = summarize(out, results, timings, time.perf_counter() - start, args)
    print(summary)
    print(f"total wall time {(time.perf_counter() - start) / 60:.1f} min; files in {out}")
    return 0


# ----------------------------------------------------------------------------------------------
def generate(path: Path, args: argparse.Namespace) -> Path:
    from .sim.generate import generate_dataset

    if (path / "meta" / "info.json").is_file():
        print(f"[1/4] dataset: reusing {path}")
        return path
    print("[1/4] generating scripted demonstrations")
    return generate_dataset(TASK, args.episodes, path, workers=2, seed=args.seed, overwrite=True)


def train_both(data: Path, runs: Path, args: argparse.Namespace) -> dict[str, float]:
    """Two training processes side by side; a combined progress bar from their metrics logs."""
    from .experiments import TrainRun, train_runs

    print("[2/4] training ContextVLA and single-frame side by side (1 CPU thread each)")
    return train_runs([TrainRun(name, data, runs / name, extra) for name, extra in RUNS.items()],
                      preset="cpu-demo", steps=args.steps,
                      common=[f"batch_size={args.batch_size}", f"seed={args.seed}", "overwrite=true"],
                      extra=args.overrides, jobs=2, threads_per_job=1,
                      log_name="demo_train.log", time_name="demo_train_time.json")


# ----------------------------------------------------------------------------------------------
def evaluate_all(out: Path, args: argparse.Namespace) -> dict[str, dict]:
    from .eval import compare
    from .eval.policies import HandoverFactory
    from .experiments import read_json

    ckpts = {name: out / "runs" / name / "final" for name in RUNS}
    results: dict[str, dict] = {}
    checks = {
        "rollout": [str(ckpts[n]) for n in RUNS],
        "handover": [HandoverFactory(ckpts[n], until_phase=HANDOVER_PHASE) for n in RUNS],
    }
    for i, (check, policies) in enumerate(checks.items()):
        eval_dir = out / "eval" / check
        cached = eval_dir / "comparison.json"
        if cached.is_file():
            print(f"[3/4] {check}: reusing {cached}")
        else:
            print(f"[3/4] evaluating ({check}): {args.eval_episodes} episodes per policy, same seeds")
            compare(policies, TASK, episodes=args.eval_episodes, seed=10_000 + args.seed, out_dir=eval_dir,
                    names=list(RUNS), videos=1 if check == "rollout" else 0, workers=2, progress=True)
        results[check] = read_json(cached)
    return results


def summarize(out: Path, results: dict[str, dict], timings: dict[str, float], wall: float,
              args: argparse.Namespace) -> str:
    from .experiments import plot_training_curves, rate_cell
    from .train.logging import plot_loss_curve

    rows = []
    for name in RUNS:
        roll = _policy_summary(results["rollout"], name)
        hand = _policy_summary(results["handover"], name)
        rows.append({
            "policy": name,
            "success": roll["success"], "partial_success": roll["partial_success"],
            "handover_success": hand["success"],
            "latency_ms": roll.get("replan_latency_ms") or roll.get("latency_ms"),
            "train_min": timings.get(name, float("nan")) / 60,
        })
    curves = plot_training_curves(out / "training_curves.png", [out / "runs" / n for n in RUNS],
                                  title=f"training on {TASK}")
    for n in RUNS:
        plot_loss_curve(out / "runs" / n)
    for n in RUNS:
        for video in sorted((out / "eval" / "rollout").glob(f"{n}/videos/*.mp4"))[:1]:
            shutil.copy(video, out / f"rollout_{n}.mp4")
    for check in ("rollout", "handover"):
        png = out / "eval" / check / "comparison.png"
        if png.is_file():
            shutil.copy(png, out / f"success_{check}.png")

    lines = ["| policy | success (A->B->A) | partial (reached B) | handover success | ms per inference call | "
             "train time |", "|---|---|---|---|---|---|"]
    for r in rows:
        lat = r["latency_ms"] or {}
        lines.append(f"| {r['policy']} | {rate_cell(r['success'])} | {rate_cell(r['partial_success'])} | "
                     f"{rate_cell(r['handover_success'])} | {lat.get('median_ms', float('nan')):.1f} | "
                     f"{r['train_min']:.1f} min |")
    table = "\n".join(lines)
    md = (f"# contextvla demo: {TASK}\n\n{table}\n\n{args.episodes} demonstrations, {args.steps} steps, batch "
          f"{args.batch_size}, {args.eval_episodes} evaluation episodes per policy (seeds from "
          f"{10_000 + args.seed}); total wall time {wall / 60:.1f} min.\n")
    (out / "summary.md").write_text(md)
    (out / "summary.json").write_text(json.dumps({"rows": rows, "wall_s": wall, "args": {
        k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"},
        "curves": str(curves) if curves else None}, indent=2) + "\n")
    return table


def _policy_summary(comparison: list[dict], name: str) -> dict:
    for entry in comparison:
        if entry.get("policy") == name:
            return entry
    raise KeyError(f"no results for policy {name!r} in the comparison (have {[e.get('policy') for e in comparison]})")


# ----------------------------------------------------------------------------------------------
def quick(args: argparse.Namespace) -> int:
    """The core API on the tiny preset: a few training steps on one synthetic batch, then a chunk."""
    import torch
    from tqdm import tqdm

    from . import ContextVLAConfig, ContextVLAPolicy

    torch.manual_seed(args.seed)
    cfg = ContextVLAConfig.from_preset("tiny", normalization={"observation.state": "identity", "action": "identity"})
    policy = ContextVLAPolicy(cfg)
    g = torch.Generator().manual_seed(args.seed)
    b, (h, w) = 4, cfg.image_size
    batch: dict[str, Any] = {f"observation.images.{c}": torch.rand(b, cfg.num_frames, 3, h, w, generator=g)
                             for c in cfg.cameras}
    batch["observation.state"] = torch.randn(b, cfg.state_dim, generator=g)
    t = torch.linspace(0, 1, cfg.action_horizon)
    batch["action"] = torch.sin(3 * t[None, :, None] + 6.28 * torch.rand(b, 1, cfg.action_dim, generator=g))
    batch["task"] = ["pick up the cube"] * b
    prefix = policy.eval().encode(policy.prepare_observation(batch))
    print(f"tiny policy: {sum(p.numel() for p in policy.parameters()) / 1e6:.2f}M parameters; tokens per "
          f"backbone block: {prefix.layer_lengths}")
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    policy.train()
    for _ in tqdm(range(50), desc="training on one synthetic batch"):
        loss, m = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(m["loss"])
    print(f"loss: first 5 steps {sum(losses[:5]) / 5:.3f} -> last 5 steps {sum(losses[-5:]) / 5:.3f}")
    print("action chunk (sample 0, first 3 steps):\n", policy.eval().predict_action_chunk(batch)[0, :3].numpy().round(3))
    return 0
