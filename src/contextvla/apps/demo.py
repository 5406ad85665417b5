"""``contextvla demo``: ContextVLA against a single-frame policy on a built-in task (``pnp-twice`` by default).

What it does, on a CPU, from nothing:

1. generates scripted demonstrations of ``--task`` (LeRobot v3 dataset, reused if present); the
   policies read the cameras of ``--cameras`` (front + wrist, or front only);
2. trains two ``demo``-preset policies with identical settings, one after the other with every
   core (``--jobs 2``: side by side): ContextVLA (4 frames at stride 4, context token at block 2)
   and single-frame (mode ``single``);
3. evaluates both on the same seeds, and again with the handover check (the scripted expert does
   the task's first part, then the policy: e.g. on pnp-twice the first grasp, after which a
   memoryless policy cannot know where the cube came from; ``TASKS`` names the phase per task);
   with ``--jobs 2`` the first policy trained is evaluated while the other still trains;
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
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

TASK = "pnp-twice"
CAMERAS = ("front", "wrist")


@dataclass(frozen=True)
class DemoTask:
    handover_phase: str  # the expert drives until it enters this phase, then the policy
    success: str  # what success and partial success mean, for the table
    partial: str


TASKS = {
    "pnp-twice": DemoTask("carry_to_b", "A->B->A", "reached B"),  # the first grasp done, carrying to B
    "pick-place": DemoTask("carry_to_b", "A->B", "lifted"),
    "clench": DemoTask("opening", "5 cycles", "1 cycle"),  # the expert closed once; the policy opens
    "cover-stack": DemoTask("approach_far", "covered + stacked", "covered"),  # the cube is covered
    "cue-place": DemoTask("lift_cube", "on the lit pad", "lifted"),  # grasped under the light; the policy lifts
}
RUNS = {"contextvla": ["policy.mode=contextvla"], "single": ["policy.mode=single"]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output directory")
    p.add_argument("--task", default=TASK, choices=sorted(TASKS), help=f"built-in task (default {TASK})")
    p.add_argument("--cameras", default=",".join(CAMERAS),
                   help="cameras the policies read, comma-separated (default front,wrist; e.g. front)")
    p.add_argument("--episodes", type=int, default=120, help="demonstrations to generate")
    p.add_argument("--steps", type=int, default=2500, help="training steps per policy")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes per policy and check")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1,
                   help="policies trained at once (default 1: one after the other with every core, measured "
                        "faster on 2 cores than 2 side by side with 1 thread each)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per training process (default: CPU cores / jobs)")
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
    print(f"contextvla demo: {task_of(args)} ({', '.join(cameras_of(args))}), {args.episodes} demonstrations, "
          f"{args.steps} steps x 2 policies, {args.eval_episodes} evaluation episodes -> {out}")
    data = generate(getattr(args, "data", None) or out / "data" / task_of(args), args)  # validate shares one
    evaluation = PipelinedEvaluation(out, args)
    timings = train_both(data, out / "runs", args, on_finish=evaluation.on_trained)
    results = evaluation.finish()
    summary = summarize(out, results, timings, time.perf_counter() - start, args)
    print(summary)
    print(f"total wall time {(time.perf_counter() - start) / 60:.1f} min; files in {out}")
    return 0


# ----------------------------------------------------------------------------------------------
def task_of(args: argparse.Namespace) -> str:
    return getattr(args, "task", TASK)


def cameras_of(args: argparse.Namespace) -> list[str]:
    cams = [c.strip() for c in getattr(args, "cameras", ",".join(CAMERAS)).split(",") if c.strip()]
    unknown = set(cams) - set(CAMERAS)
    if not cams or unknown:
        raise ValueError(f"--cameras {getattr(args, 'cameras', '')!r}: name one or more of {list(CAMERAS)}")
    return cams


def generate(path: Path, args: argparse.Namespace) -> Path:
    from ..sim.generate import generate_dataset

    if (path / "meta" / "info.json").is_file():
        print(f"[1/4] dataset: reusing {path}")
        return path
    print("[1/4] generating scripted demonstrations")
    return generate_dataset(task_of(args), args.episodes, path, workers=2, seed=args.seed, overwrite=True)


def train_both(data: Path, runs: Path, args: argparse.Namespace,
               on_finish: Callable[[Any], None] | None = None) -> dict[str, float]:
    """Two training processes side by side; a combined progress bar from their metrics logs.
    ``on_finish(run)`` is called as soon as one of them is trained."""
    from .experiments import TrainRun, train_runs

    jobs = getattr(args, "jobs", 1)
    threads = training_threads(args)
    how = "side by side" if jobs > 1 else "one after the other"
    print(f"[2/4] training ContextVLA and single-frame {how} ({threads} CPU thread(s) each)")
    cams = [] if cameras_of(args) == list(CAMERAS) else [f"policy.cameras=[{','.join(cameras_of(args))}]"]
    return train_runs([TrainRun(name, data, runs / name, extra + cams) for name, extra in RUNS.items()],
                      preset="cpu-demo", steps=args.steps,
                      common=[f"batch_size={args.batch_size}", f"seed={args.seed}", "overwrite=true"],
                      extra=args.overrides, jobs=jobs, threads_per_job=threads,
                      log_name="demo_train.log", time_name="demo_train_time.json", on_finish=on_finish)


def training_threads(args: argparse.Namespace) -> int:
    if getattr(args, "threads", None):
        return int(args.threads)
    return max(1, (os.cpu_count() or 1) // max(1, getattr(args, "jobs", 1)))


# ----------------------------------------------------------------------------------------------
CHECKS = ("rollout", "handover")  # from the start; the expert does the first grasp, then the policy


def eval_policy(out: Path, name: str, episodes: int, seed: int, workers: int, progress: bool = True,
                threads: int | None = None, task: str = TASK) -> None:
    """Both checks for one trained policy, on seeds ``seed .. seed + episodes - 1``; a check whose
    ``results.json`` already holds these seeds (and is newer than the checkpoint) is skipped."""
    from ..eval import evaluate
    from ..eval.policies import HandoverFactory
    from .experiments import evaluated

    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    ckpt = out / "runs" / name / "final"
    seeds = list(range(seed, seed + episodes))
    for check in CHECKS:
        check_dir = out / "eval" / check / name
        if evaluated(check_dir / "results.json", ckpt, seeds):
            continue
        policy = str(ckpt) if check == "rollout" else HandoverFactory(ckpt, until_phase=TASKS[task].handover_phase)
        evaluate(policy, task, episodes=episodes, seed=seed, out_dir=check_dir, policy_name=name,
                 videos=1 if check == "rollout" else 0, video_cameras="all", workers=workers, progress=progress)


class PipelinedEvaluation:
    """Evaluates a policy as soon as it is trained, on the core its training freed, while the other
    policy still trains (a spawned process, one thread); the rest is evaluated after training with
    every core. Then one comparison per check is written from the stored results (same seeds)."""

    def __init__(self, out: Path, args: argparse.Namespace):
        self.out, self.args = out, args
        self.seed = 10_000 + args.seed
        self.trained: list[str] = []
        self.background: dict[str, Any] = {}

    def on_trained(self, run: Any) -> None:
        self.trained.append(run.name)
        if self.args.jobs > 1 and len(self.trained) < len(RUNS):  # the other still trains: use the freed core
            import multiprocessing

            print(f"[3/4] evaluating {run.name} in the background while the other policy trains")
            proc = multiprocessing.get_context("spawn").Process(
                target=eval_policy,
                args=(self.out, run.name, self.args.eval_episodes, self.seed, 1, False, 1, task_of(self.args)),
                name=f"eval-{run.name}")
            proc.start()
            self.background[run.name] = proc

    def finish(self) -> dict[str, dict]:
        from ..eval import write_comparison
        from ..eval.results import StoredResult
        from .experiments import read_json

        for name in RUNS:
            if name in self.background:
                continue
            busy = any(p.is_alive() for p in self.background.values())
            workers = 1 if busy else max(1, min(os.cpu_count() or 1, 8, self.args.eval_episodes))
            print(f"[3/4] evaluating {name}: {self.args.eval_episodes} episodes per check "
                  f"({', '.join(CHECKS)}), seeds {self.seed}..{self.seed + self.args.eval_episodes - 1}")
            eval_policy(self.out, name, self.args.eval_episodes, self.seed, workers=workers, task=task_of(self.args))
        for name, proc in self.background.items():
            proc.join()
            if proc.exitcode != 0:
                raise RuntimeError(f"the background evaluation of {name} failed (exit {proc.exitcode}); "
                                   f"its output is above; rerun the demo to retry it")
        results = {}
        for check in CHECKS:
            eval_dir = self.out / "eval" / check
            write_comparison([StoredResult.load(eval_dir / n / "results.json") for n in RUNS], eval_dir)
            results[check] = read_json(eval_dir / "comparison.json")
        return results


def summarize(out: Path, results: dict[str, dict], timings: dict[str, float], wall: float,
              args: argparse.Namespace) -> str:
    from ..train.logging import plot_loss_curve
    from .experiments import plot_training_curves, rate_cell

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
    task = TASKS[task_of(args)]
    curves = plot_training_curves(out / "training_curves.png", [out / "runs" / n for n in RUNS],
                                  title=f"training on {task_of(args)} ({'+'.join(cameras_of(args))})")
    for n in RUNS:
        plot_loss_curve(out / "runs" / n)
    for n in RUNS:
        for video in sorted((out / "eval" / "rollout").glob(f"{n}/videos/*.mp4"))[:1]:
            shutil.copy(video, out / f"rollout_{n}.mp4")
    for check in ("rollout", "handover"):
        png = out / "eval" / check / "comparison.png"
        if png.is_file():
            shutil.copy(png, out / f"success_{check}.png")

    lines = [f"| policy | success ({task.success}) | partial ({task.partial}) | handover success | "
             "ms per inference call | train time |", "|---|---|---|---|---|---|"]
    for r in rows:
        lat = r["latency_ms"] or {}
        lines.append(f"| {r['policy']} | {rate_cell(r['success'])} | {rate_cell(r['partial_success'])} | "
                     f"{rate_cell(r['handover_success'])} | {lat.get('median_ms', float('nan')):.1f} | "
                     f"{r['train_min']:.1f} min |")
    table = "\n".join(lines)
    md = (f"# contextvla demo: {task_of(args)}, cameras {'+'.join(cameras_of(args))}\n\n{table}\n\n"
          f"{args.episodes} demonstrations, {args.steps} steps, batch "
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

    from .. import ContextVLAConfig, ContextVLAPolicy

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
    chunk = policy.eval().predict_action_chunk(batch)
    print("action chunk (sample 0, first 3 steps):\n", chunk[0, :3].numpy().round(3))
    return 0
