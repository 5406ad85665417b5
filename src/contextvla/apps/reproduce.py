"""``contextvla reproduce --suite nonmarkov``: the paper-style tables on the built-in tasks, from nothing.

For every built-in task (``pnp-twice``, ``cover-stack``, ``clench``, ``pick-place``):

1. generate scripted demonstrations (``out/data/<task>``);
2. train ``single``, ``full`` (8 frames), ``contextvla`` (8 frames, n=2), ``drop`` (8 frames,
   n=2) and ``mem`` (8 frames, MEM-style video memory in the vision tower) through ``python -m
   contextvla train`` subprocesses, ``--jobs`` at a time across tasks (``out/runs/<task>/<run>``);
   on ``pnp-twice`` also the Table 7 ablation: ContextVLA with 2 / 4 frames (n=2) and with n=1 / 3 / 4
   (8 frames) -- the 8-frame n=2 run is the ``contextvla`` one; n=3 is not in the paper (1, 2, 4 of
   18 blocks): it is the deepest n the 4-block ``demo`` policy takes -- and ``mem`` with 2 / 4 frames
   (the history-length comparison of the two ways to give the policy a history);
3. as soon as a task's last run is trained (the other job slots go on training), evaluate its runs
   on the same seeds (``out/eval/<task>``; exact McNemar p-values vs ``single``, and for ``mem``
   also vs ``contextvla`` with the same frames);
4. write ``results.md`` (Table 4: methods x tasks; Table 7: the ablation with train time and ms
   per inference call; the history-length table, contextvla vs mem), ``results.json``,
   ``table4.png``, ``table7.png``, ``history.png`` and the training curves.

Every stage is skipped when its output exists (a dataset, a run's ``final/`` checkpoint, a run's
evaluation), so an interrupted reproduction resumes where it stopped; ``--fresh`` starts over.
Settings that contradict finished outputs (another number of demonstrations, other train
settings) stop with an error instead of mixing the two. A run the budget's policy cannot build
(n=4 needs more than 4 backbone blocks; the ``demo`` policy has 4) is listed as not trained.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from . import reproduce_report as report
from .experiments import (
    TrainRun,
    TrainRunError,
    evaluated,
    plot_training_curves,
    read_json,
    train_command,
)

SUITES: dict[str, tuple[str, ...]] = {"nonmarkov": ("pnp-twice", "cover-stack", "clench", "pick-place")}
PARTIAL = {"pnp-twice": "placed on B", "cover-stack": "cube covered", "clench": "one close-open cycle",
           "pick-place": "cube lifted"}
METHODS = ("single", "full", "contextvla", "drop", "mem")  # Table 4 rows
METHOD_NOTES = {  # what each row computes (context.BLOCK_RULES); written under Table 4
    "single": "the current frame only, the backbone's own attention",
    "full": "8 frames through every block with the backbone's own attention (bidirectional over all frames and "
            "the text on these PaliGemma-style policies: the paper's uncompressed baseline; not cacheable)",
    "contextvla": "8 frames, the paper's causal rule in blocks < n = 2, one context token, the backbone's own "
                  "attention from block n on",
    "drop": "as contextvla, the past discarded at block n without a context token",
    "mem": "8 frames through the vision tower with MEM's frame-causal space-time attention (LeRobot pi05's visual "
           "memory) in both of its 2 layers (mem_temporal_every=1), only the current frame's tokens reach the VLM, "
           "which then runs single's path",
}
# Both budgets' policies (demo, small) have 2-layer vision towers: the reference's every-4th layer would give
# no space-time layer; 1 makes both layers attend across frames (2 would keep one, the last).
MEM_TEMPORAL_EVERY = 1
HISTORY = (2, 4, 8)  # the history-length comparison on the ablation task: contextvla (n=2) vs mem
ABLATION_TASK = "pnp-twice"
ABLATION = [(2, 2), (4, 2), (8, 2), (8, 1), (8, 2), (8, 3), (8, 4)]  # Table 7 rows: (frames, n)
EVAL_SEED = 10_000  # evaluation episode i of every policy uses seed EVAL_SEED + --seed + i


class ReproduceError(ValueError):
    """Bad arguments, or outputs on disk that contradict the requested settings."""


@dataclass
class Budget:
    name: str
    preset: str  # the train preset (it names the policy preset)
    episodes: int  # demonstrations per task
    steps: int
    batch_size: int
    eval_episodes: int
    jobs: int  # training processes side by side
    threads_per_job: int | None  # CPU threads per training process (None = as the environment says)
    workers: int  # processes for generating demonstrations and for evaluation episodes
    eval_device: str | None  # None = the checkpoint loads on the CPU
    overrides: list[str] = field(default_factory=list)  # train overrides of the budget (before --set)


BUDGETS = {
    "cpu": Budget("cpu", "cpu-demo", episodes=120, steps=3000, batch_size=32, eval_episodes=20, jobs=2,
                  threads_per_job=1, workers=2, eval_device=None),
    "gpu": Budget("gpu", "cpu-small", episodes=200, steps=10000, batch_size=32, eval_episodes=50, jobs=1,
                  threads_per_job=None, workers=8, eval_device="cuda",
                  overrides=["device=cuda", "dataset.num_workers=4", "checkpoint.every=2000"]),
}


@dataclass(frozen=True)
class Run:
    task: str
    name: str
    overrides: tuple[str, ...]

    @property
    def key(self) -> str:
        return f"{self.task}/{self.name}"


@dataclass
class Plan:
    tasks: list[str]
    runs: list[Run]  # deduplicated, in training order (Table 4 methods first)
    ablation: list[tuple[int, int, str]]  # Table 7 rows: (frames, n, run name); empty without the ablation task
    history: list[tuple[int, str, str]] = field(default_factory=list)  # (frames, contextvla run, mem run) rows
    skipped: dict[str, str] = field(default_factory=dict)  # run key -> why this budget cannot train it


# ----------------------------------------------------------------------------------------------
# the plan
# ----------------------------------------------------------------------------------------------
def method_overrides(mode: str, frames: int = 8, n: int = 2) -> tuple[str, ...]:
    """The policy overrides of one method (explicit, so a preset's defaults do not change the plan)."""
    if mode == "single":
        return ("policy.mode=single",)
    out = (f"policy.mode={mode}", f"policy.num_frames={frames}")
    if mode == "mem":
        return out + (f"policy.mem_temporal_every={MEM_TEMPORAL_EVERY}",)
    return out + (f"policy.compress_layer={n}",) if mode in ("contextvla", "drop") else out


def mem_name(frames: int) -> str:
    return "mem" if frames == 8 else f"mem-f{frames}"


def ablation_name(frames: int, n: int) -> str:
    if (frames, n) == (8, 2):
        return "contextvla"
    return f"contextvla-f{frames}" if n == 2 else f"contextvla-n{n}" if frames == 8 else f"contextvla-f{frames}-n{n}"


def task_candidates(task: str) -> list[tuple[str, tuple[str, ...]]]:
    runs = [(m, method_overrides(m)) for m in METHODS]
    if task == ABLATION_TASK:
        runs += [(ablation_name(f, n), method_overrides("contextvla", f, n)) for f, n in ABLATION]
        runs += [(mem_name(f), method_overrides("mem", f)) for f in HISTORY]
    return runs


def run_names(suite: str = "nonmarkov") -> list[str]:
    """Every run name of the suite (what ``--only`` accepts)."""
    names: list[str] = []
    for task in SUITES[suite]:
        for name, _ in task_candidates(task):
            if name not in names:
                names.append(name)
    return names


def _split(values: list[str] | None) -> list[str]:
    return [v.strip() for text in values or [] for v in text.split(",") if v.strip()]


def build_plan(suite: str = "nonmarkov", tasks: list[str] | None = None, only: list[str] | None = None) -> Plan:
    """The deduplicated runs of ``suite``, restricted to ``tasks`` and to the run names in ``only``."""
    valid_tasks = SUITES[suite]
    tasks = _split(tasks) or list(valid_tasks)
    bad = [t for t in tasks if t not in valid_tasks]
    if bad:
        raise ReproduceError(f"unknown task(s) {bad} in --tasks; valid tasks: {', '.join(valid_tasks)}")
    tasks = [t for t in valid_tasks if t in tasks]  # suite order, no repeats
    only = _split(only)
    bad = [n for n in only if n not in run_names(suite)]
    if bad:
        raise ReproduceError(f"unknown run name(s) {bad} in --only; valid names: {', '.join(run_names(suite))}")
    runs: list[Run] = []
    ablation: list[tuple[int, int, str]] = []
    history: list[tuple[int, str, str]] = []
    for task in tasks:
        seen: dict[tuple[str, ...], str] = {}  # identical overrides -> one run (the first name)
        for name, overrides in task_candidates(task):
            key = tuple(sorted(overrides))
            if key in seen:
                continue
            seen[key] = name
            if not only or name in only:
                runs.append(Run(task, name, overrides))
        if task == ABLATION_TASK:
            have = {r.name for r in runs if r.task == task}
            rows = [(f, n, seen[tuple(sorted(method_overrides("contextvla", f, n)))]) for f, n in ABLATION]
            if any(name in have for _, _, name in rows):
                ablation = [(f, n, name if name in have else "") for f, n, name in rows]
            pairs = [(f, ablation_name(f, 2), mem_name(f)) for f in HISTORY]
            if any(c in have or m in have for _, c, m in pairs):
                history = [(f, c if c in have else "", m if m in have else "") for f, c, m in pairs]
    if not runs:
        raise ReproduceError(f"--only {','.join(only)} selects no run of the task(s) {', '.join(tasks)}")
    return Plan(tasks, runs, ablation, history)


def check_plan(plan: Plan, budget: Budget, extra: list[str]) -> None:
    """Resolve every run's train config now: a bad ``--set`` raises, a run the policy cannot build is skipped."""
    from ..train.config import ConfigError, load_config

    common = [f"steps={budget.steps}", *_common(budget, 0)]
    try:
        load_config(preset=budget.preset, overrides=[*common, *extra])
    except ConfigError as e:
        raise ReproduceError(f"bad train settings (--set / budget {budget.name}): {e}") from e
    for run in plan.runs:
        try:
            load_config(preset=budget.preset, overrides=[*common, *run.overrides, *extra])
        except ConfigError as e:
            plan.skipped[run.key] = str(e)


def resolve_budget(args: argparse.Namespace) -> Budget:
    b = BUDGETS[args.budget]
    given = {k: getattr(args, k) for k in ("episodes", "steps", "batch_size", "eval_episodes", "jobs", "workers")
             if getattr(args, k, None) is not None}
    for k, v in given.items():
        if v < 1:
            raise ReproduceError(f"--{k.replace('_', '-')} {v} must be >= 1")
    return replace(b, **given)


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    from . import ranking

    p.add_argument("--protocol", choices=("tables", "ranking"), default="tables",
                   help="tables: the paper-style Table 4 / Table 7 runs (one training seed, below); ranking: several "
                        "training seeds per cell in three regimes, paired seed x episode statistics "
                        "(contextvla.apps.ranking)")
    ranking.add_arguments(p)
    p.add_argument("--suite", choices=sorted(SUITES), default="nonmarkov", help="the task suite")
    p.add_argument("--budget", choices=sorted(BUDGETS), default="cpu",
                   help="cpu: the demo policy (cpu-demo preset), 1 thread x 2 jobs; gpu: the small policy on CUDA")
    p.add_argument("--out", type=Path, help="output directory (default: outputs/reproduce/<suite>-<budget>)")
    p.add_argument("--tasks", action="append", metavar="A,B",
                   help=f"only these tasks ({', '.join(SUITES['nonmarkov'])})")
    p.add_argument("--only", action="append", metavar="RUN,RUN", help="only these runs (e.g. single,contextvla)")
    p.add_argument("--episodes", type=int, help="demonstrations per task (budget default)")
    p.add_argument("--steps", type=int, help="training steps per run (budget default)")
    p.add_argument("--batch-size", type=int, help="batch size (budget default)")
    p.add_argument("--eval-episodes", type=int, help="evaluation episodes per run (budget default)")
    p.add_argument("--jobs", type=int, help="training processes side by side (budget default)")
    p.add_argument("--workers", type=int, help="processes for demonstration generation and evaluation")
    p.add_argument("--videos", type=int, default=1, help="rollout videos per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="train-config override for every run, e.g. optimizer.lr=5e-4")
    p.add_argument("--fresh", action="store_true", help="delete --out first")
    p.add_argument("--dry-run", action="store_true", help="print the budget and the training commands, run nothing")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "protocol", "tables") == "ranking":
        from . import ranking

        return ranking.run(args)
    start = time.perf_counter()
    try:
        budget = resolve_budget(args)
        plan = build_plan(args.suite, args.tasks, args.only)
        check_plan(plan, budget, args.overrides)
    except ReproduceError as e:
        print(f"contextvla reproduce: error: {e}", file=sys.stderr)
        return 2
    out: Path = args.out or Path("outputs/reproduce") / f"{args.suite}-{budget.name}"
    print(describe(plan, budget, args, out))
    if args.dry_run:
        for r in plan.runs:
            if r.key not in plan.skipped:
                print(" ".join(["python", *train_command(*_train_run(out, r, budget, args))[1:]]))
        return 0
    if args.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        todo = {t: [r for r in plan.runs if r.task == t and r.key not in plan.skipped] for t in plan.tasks}
        for i, (task, runs) in enumerate(todo.items()):  # datasets first (minutes): then no core waits on one
            print(f"[{task} {i + 1}/{len(todo)}] dataset for {len(runs)} training run(s)")
            if runs:
                ensure_dataset(task, out / "data" / task, budget, args.seed)
        train_and_evaluate(out, todo, plan, budget, args, start)
    except (ReproduceError, TrainRunError) as e:
        print(f"contextvla reproduce: error: {e}", file=sys.stderr)
        return 2 if isinstance(e, ReproduceError) else 1
    table = write_report(out, plan, budget, args, time.perf_counter() - start)
    print(table)
    print(f"total wall time {(time.perf_counter() - start) / 60:.1f} min; files in {out}")
    return 0


def describe(plan: Plan, budget: Budget, args: argparse.Namespace, out: Path) -> str:
    threads = f"{budget.threads_per_job} thread(s)" if budget.threads_per_job else "default threads"
    lines = [f"contextvla reproduce --suite {args.suite}, budget {budget.name}: train preset {budget.preset}, "
             f"{budget.episodes} demonstrations per task, {budget.steps} steps, batch {budget.batch_size}, "
             f"{budget.eval_episodes} evaluation episodes per run, {budget.jobs} training job(s) x {threads}, "
             f"{budget.workers} worker(s)" + (f", extra settings {' '.join(args.overrides)}" if args.overrides else ""),
             (f"{len(plan.tasks)} task(s) ({', '.join(plan.tasks)}), {len(plan.runs) - len(plan.skipped)} training "
              f"run(s) -> {out}")]
    lines += [f"  skipped {key}: {why}" for key, why in plan.skipped.items()]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# the stages
# ----------------------------------------------------------------------------------------------
def ensure_dataset(task: str, path: Path, budget: Budget, seed: int) -> Path:
    from ..sim.generate import generate_dataset, read_summary

    if (path / "meta" / "info.json").is_file():
        s = read_summary(path)
        if (s.get("episodes"), s.get("generation_seed")) != (budget.episodes, seed):
            raise ReproduceError(f"{path} holds {s.get('episodes')} demonstrations (seed {s.get('generation_seed')}), "
                                 f"asked for {budget.episodes} (seed {seed}): use --fresh or another --out")
        print(f"  dataset: reusing {path}")
        return path
    return generate_dataset(task, budget.episodes, path, workers=min(budget.workers, budget.episodes), seed=seed,
                            overwrite=True)


def _common(budget: Budget, seed: int) -> list[str]:
    """The train overrides every run of this budget gets (before its own and ``--set``)."""
    return [f"batch_size={budget.batch_size}", f"seed={seed}", "overwrite=true", *budget.overrides]


def _train_run(out: Path, run: Run, budget: Budget, args: argparse.Namespace):
    common = _common(budget, args.seed)
    train_run = TrainRun(run.name, out / "data" / run.task, out / "runs" / run.task / run.name, list(run.overrides))
    return train_run, budget.preset, budget.steps, common, args.overrides


def train_and_evaluate(out: Path, todo: dict[str, list[Run]], plan: Plan, budget: Budget,
                       args: argparse.Namespace, start: float) -> dict[str, float]:
    """Train every run of ``todo`` (task -> runs), ``budget.jobs`` at a time ACROSS tasks, so a core freed
    at the end of one task starts the next task's runs instead of waiting; a task is evaluated (and the
    report rewritten) as soon as its last run is trained, while the other job slots keep training."""
    from . import experiments

    runs = {r.key: r for task_runs in todo.values() for r in task_runs}
    left = {task: {r.key for r in task_runs} for task, task_runs in todo.items()}
    specs = []
    for run in runs.values():
        train_run, preset, steps, common, extra = _train_run(out, run, budget, args)
        specs.append(replace(train_run, name=run.key))  # names are unique across tasks ("clench/single")

    def finished(train_run: TrainRun) -> None:
        task = runs[train_run.name].task
        left[task].discard(train_run.name)
        if not left[task]:
            print(f"[{task}] every run trained: evaluation")
            evaluate_task(out, task, [r.name for r in todo[task]], budget, args)
            write_report(out, plan, budget, args, time.perf_counter() - start)

    if not specs:
        return {}
    return experiments.train_runs(specs, preset=preset, steps=steps, common=common, extra=extra, jobs=budget.jobs,
                                  threads_per_job=budget.threads_per_job, check_settings=True, on_finish=finished)


def _eval_seeds(args: argparse.Namespace, budget: Budget) -> list[int]:
    return [EVAL_SEED + args.seed + i for i in range(budget.eval_episodes)]


def evaluate_task(out: Path, task: str, names: list[str], budget: Budget, args: argparse.Namespace) -> None:
    """Evaluate the runs of ``task`` not yet evaluated on these seeds; rewrite the task's comparison files."""
    from ..eval import compare, write_comparison
    from ..eval.results import StoredResult

    eval_dir, seeds = out / "eval" / task, _eval_seeds(args, budget)
    ckpts = {n: out / "runs" / task / n / "final" for n in names}
    todo = [n for n in names if not evaluated(eval_dir / n / "results.json", ckpts[n], seeds)]
    for n in names:
        if n not in todo:
            print(f"  eval {n}: reusing {eval_dir / n / 'results.json'}")
    if todo:
        print(f"  evaluating {', '.join(todo)} on {task}: {budget.eval_episodes} episodes each, seeds "
              f"{seeds[0]}..{seeds[-1]}")
        kw = {"device": budget.eval_device} if budget.eval_device else {}
        with _eval_threads(budget):
            compare([str(ckpts[n]) for n in todo], task, episodes=budget.eval_episodes, seed=seeds[0],
                    out_dir=eval_dir / ".new", names=todo, videos=args.videos, workers=budget.workers,
                    progress=True, **kw)
        for n in todo:
            if (eval_dir / n).exists():
                shutil.rmtree(eval_dir / n)
            (eval_dir / ".new" / n).rename(eval_dir / n)
        shutil.rmtree(eval_dir / ".new")
    stored = [StoredResult(read_json(eval_dir / n / "results.json")) for n in names
              if (eval_dir / n / "results.json").is_file()]
    if stored:
        write_comparison(stored, eval_dir)  # all runs of the task (p-values vs the first: single)


@contextlib.contextmanager
def _eval_threads(budget: Budget):
    """An evaluation in this process (one worker) runs on ``threads_per_job`` torch threads, as training does
    (worker processes get ``cpu_count // workers`` threads each: one per worker on 2 cores)."""
    import torch

    before = torch.get_num_threads()
    if budget.threads_per_job and min(budget.workers, budget.eval_episodes) == 1:
        torch.set_num_threads(budget.threads_per_job)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ----------------------------------------------------------------------------------------------
# results: collected from the json files on disk, then tables and plots
# ----------------------------------------------------------------------------------------------
def collect(out: Path, plan: Plan, budget: Budget, args: argparse.Namespace, wall_s: float) -> dict[str, Any]:
    """``results.json``'s content: one record per planned run, read from its train / eval jsons."""
    from ..eval import mcnemar_exact_p

    seeds = _eval_seeds(args, budget)
    records = []
    for run in plan.runs:
        run_dir, eval_json = out / "runs" / run.task / run.name, out / "eval" / run.task / run.name / "results.json"
        rec: dict[str, Any] = {"task": run.task, "name": run.name, "overrides": list(run.overrides),
                               "skipped": plan.skipped.get(run.key), "run_dir": str(run_dir),
                               "train_s": read_json(run_dir / "train_time.json").get("seconds")}
        cfg = read_json(run_dir / "final" / "config.json")
        rec["policy"] = {k: cfg.get(k) for k in ("preset", "mode", "num_frames", "frame_stride", "compress_layer",
                                                 "mem_temporal_every")
                         } if cfg else None
        ev = read_json(eval_json)
        if ev and ev.get("seeds") == seeds:
            lat = ev.get("replan_latency_ms") or ev.get("latency_ms") or {}
            rec.update(success=ev["success"], partial_success=ev["partial_success"],
                       ms_per_call=lat.get("median_ms"), eval_wall_s=ev.get("wall_s"),
                       _successes=[bool(e["success"]) for e in ev.get("per_episode", [])])
        records.append(rec)
    for rec in records:  # exact McNemar vs single on the paired seeds
        base = next((r for r in records if r["task"] == rec["task"] and r["name"] == "single"), None)
        if "_successes" in rec and base is not None and base is not rec and "_successes" in base \
                and len(base["_successes"]) == len(rec["_successes"]):
            rec["p_vs_single"] = mcnemar_exact_p(base["_successes"], rec["_successes"])
        rival = next((r for r in records if r["task"] == rec["task"] and r["name"] == _contextvla_of(rec["name"])),
                     None)  # mem: the contextvla run with the same frames
        if "_successes" in rec and rival is not None and "_successes" in rival \
                and len(rival["_successes"]) == len(rec["_successes"]):
            rec["p_vs_contextvla"] = mcnemar_exact_p(rival["_successes"], rec["_successes"])
    for rec in records:
        rec.pop("_successes", None)
    train = [r["train_s"] for r in records if r.get("train_s") is not None]
    evals = [r["eval_wall_s"] for r in records if r.get("eval_wall_s") is not None]
    return {"suite": args.suite, "budget": asdict(budget), "seed": args.seed, "eval_seeds": [seeds[0], seeds[-1]],
            "extra_overrides": list(args.overrides), "tasks": plan.tasks, "runs": records,
            "methods": list(METHODS), "method_notes": dict(METHOD_NOTES), "ablation_task": ABLATION_TASK,
            "partial": {t: PARTIAL.get(t, "as the task defines it") for t in plan.tasks},
            "ablation": [{"frames": f, "n": n, "run": name} for f, n, name in plan.ablation],
            "history": [{"frames": f, "contextvla": c, "mem": m} for f, c, m in plan.history],
            "wall_s": wall_s, "train_s_total": sum(train), "eval_s_total": sum(evals)}


def _contextvla_of(name: str) -> str | None:
    """The contextvla run a mem run is compared with (same frames), else None."""
    frames = next((f for f in HISTORY if mem_name(f) == name), None)
    return None if frames is None else ablation_name(frames, 2)


def write_report(out: Path, plan: Plan, budget: Budget, args: argparse.Namespace, wall_s: float) -> str:
    results = collect(out, plan, budget, args, wall_s)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    md = report.markdown(results)
    (out / "results.md").write_text(md)
    report.plot_table4(results, out / "table4.png")
    if results["ablation"]:
        report.plot_table7(results, out / "table7.png")
    if results["history"]:
        report.plot_history(results, out / "history.png")
    for task in plan.tasks:
        dirs = [out / "runs" / task / r.name for r in plan.runs if r.task == task]
        if any((d / "metrics.jsonl").is_file() for d in dirs):
            plot_training_curves(out / f"training_curves_{task}.png", dirs, title=f"training on {task}")
    return md
