"""``contextvla reproduce --protocol ranking``: rank the methods with several training seeds, in
the paper's regime (a pretrained single-frame base fine-tuned per task, pi0's depth ratio) and
beside it from scratch, with paired statistics whose unit of replication is the training seed.

Regimes (:data:`REGIMES`, fixed before any run; nothing is tuned per method, and every run uses the
same recipe: ``cpu-demo``'s 1500 steps, batch 32, AdamW 1e-3 with warmup and cosine decay):

- ``finetune-deep``: the ``deep`` policy (12 blocks, n = 2; pi0 has 18 and n = 2) fine-tuned with
  ``init_from`` from the **base**, a single-frame policy pretrained on a mixture of every built-in
  task with randomized variants (colours, camera pose, instruction wording); single, full,
  contextvla and drop. This is the paper's regime at CPU scale (pi0_base -> pi0 + ContextVLA).
- ``finetune-via-m``: contextvla and drop as in ``finetune-deep``, with the action decoder kept from
  the past frames' keys (``decoder_sees_past=False``): the past reaches the actions only through ``m``
  (contextvla) and the current frame's attention in blocks < n (both). Added after the first
  ``finetune-deep`` cells showed their contextvla policies reading the past directly, not through m.
- ``scratch-deep``: contextvla and drop, the same ``deep`` policy from random init (depth without
  pretraining).
- ``scratch-demo``: contextvla and drop, the 4-block ``demo`` policy from random init (the regime of
  our earlier tables: half of its blocks see the past directly).

Protocol: every (regime, task, method) cell is trained with each of ``--seeds`` (default 0, 1, 2:
data order, initialization where there is one, flow noise) on the same demonstrations, and every
run is evaluated on the same ``--eval-episodes`` (default 50) episode seeds ``EVAL_SEED + i``, so
runs pair by episode across methods, seeds and regimes. The report (:mod:`contextvla.apps.ranking_report`)
gives each cell's mean over seeds with a hierarchical-bootstrap 95% interval and the per-seed
numbers, and paired seed x episode bootstrap tests (:mod:`contextvla.eval.seed_stats`). For every
contextvla run, ``contextvla inspect`` records what its context token carries (attention mass, a
linear probe of the task phase, success with ``m`` unattendable).

Which path the past takes (:data:`PATH_ABLATIONS`): the same weights are evaluated again with one
path from the past to the actions closed: ``m`` unattendable (``mode=drop``), the decoder kept from
the past frames' keys in blocks < n (``decoder_sees_past=False``), or both (then the past reaches the
actions only through the current frame's attention in blocks < n); ``drop`` runs with the decoder kept
from the past. They need the checkpoint, so they run while it exists (after training, or for finished
runs whose checkpoint is still on disk); ``m-masked`` is part of a contextvla run being done.

Order and resume: the base first, then seed-major (every cell's seed 0 before any seed 1), the
fine-tuned regime first within a seed, so an interrupted grid holds whole seeds. A run is done
when its evaluation (and, for contextvla, its inspection) is on disk with these settings; its
checkpoint may be gone (the small records are what the repository keeps), so a later session with
the same frozen checkout resumes from the records alone; a run cut mid-training continues from its
last checkpoint (every 250 steps). ``--jobs`` training processes run side by
side (1 thread each); a finished run is evaluated at once on the core it frees.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .experiments import (
    TRAINING_RECORD,
    TrainRun,
    TrainRunError,
    checkout_id,
    claim,
    evaluated,
    keep_training_record,
    read_json,
    train_command,
    training_settings,
)
from .path_ablations import PATH_ABLATIONS, effective_ablations

# The memory tasks of the grid: the phase of the task (pnp-twice), a count (clench), a cue seen before
# (cue-place). cover-stack is left out: no policy learnt to cover the cube (docs/results.md), so it
# ranks nothing; pick-place is the Markovian control. The base is pretrained on all five.
TASKS = ("pnp-twice", "clench", "cue-place")
BASE_TASKS = ("pnp-twice", "clench", "cover-stack", "pick-place", "cue-place")
EVAL_SEED = 10_000
FRAMES, N = 8, 2
DEMOS = 120  # demonstrations per fine-tuning task (generation seed 0), as in `reproduce`
EVAL_MAX_STEPS: int | None = None  # None: the task's episode length (tests shorten it)


@dataclass(frozen=True)
class Regime:
    name: str
    preset: str  # train preset (names the policy preset)
    steps: int
    from_base: bool
    methods: tuple[str, ...]
    overrides: tuple[str, ...] = ()  # train overrides of every run of the regime
    note: str = ""


@dataclass(frozen=True)
class Base:
    """The pretrained single-frame base (``--protocol ranking`` trains it once, before the grid)."""

    preset: str = "cpu-deep"
    tasks: tuple[str, ...] = BASE_TASKS
    episodes_per_task: int = 100
    variants: bool = True
    steps: int = 6000
    seed: int = 0
    generation_seed: int = 7  # not 0: the base's episodes are not the fine-tuning demonstrations


# One recipe for every run (cpu-demo's: 1500 steps, batch 32, AdamW 1e-3, warmup 200, cosine to 5%): the
# fine-tuned and the scratch runs of the deep policy differ in their initialization only.
STEPS = 1500
REGIMES: dict[str, Regime] = {
    "finetune-deep": Regime("finetune-deep", "cpu-deep", STEPS, True, ("single", "full", "contextvla", "drop"), (),
                            "deep policy (12 blocks, n=2) fine-tuned from the base"),
    "finetune-via-m": Regime("finetune-via-m", "cpu-deep", STEPS, True, ("contextvla", "drop"),
                             ("policy.decoder_sees_past=false",),
                             "finetune-deep with the action decoder kept from the past frames' keys: the past reaches "
                             "it only through m (contextvla) or the current tokens (both)"),
    "scratch-deep": Regime("scratch-deep", "cpu-deep", STEPS, False, ("contextvla", "drop"), (),
                           "deep policy (12 blocks, n=2) from random init"),
    "scratch-demo": Regime("scratch-demo", "cpu-demo", STEPS, False, ("contextvla", "drop"), (),
                           "demo policy (4 blocks, n=2) from random init"),
}
BASE = Base()


class RankingError(ValueError):
    """Bad arguments, or outputs on disk that contradict the requested settings."""


@dataclass(frozen=True)
class Cell:
    regime: str
    task: str
    method: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.regime}/{self.task}/{self.method}/s{self.seed}"


@dataclass
class Settings:
    out: Path
    regimes: list[str]
    tasks: list[str]
    methods: list[str] | None
    seeds: list[int]
    eval_episodes: int
    jobs: int
    workers: int
    inspect_episodes: int
    extra: list[str] = field(default_factory=list)

    @property
    def eval_seeds(self) -> list[int]:
        return [EVAL_SEED + i for i in range(self.eval_episodes)]


# ----------------------------------------------------------------------------------------------
# the plan
# ----------------------------------------------------------------------------------------------
def method_overrides(method: str) -> tuple[str, ...]:
    from .reproduce import method_overrides as table_overrides

    return table_overrides(method, FRAMES, N)


def plan(s: Settings) -> list[Cell]:
    """Every cell of the grid in training order: seed-major, regimes in ``s.regimes`` order."""
    cells = []
    for seed in s.seeds:
        for r in s.regimes:
            for task in s.tasks:
                for m in REGIMES[r].methods:
                    if s.methods is None or m in s.methods:
                        cells.append(Cell(r, task, m, seed))
    return cells


def _split(values: list[str] | None) -> list[str]:
    return [v.strip() for text in values or [] for v in text.split(",") if v.strip()]


def settings_from_args(args: argparse.Namespace) -> Settings:
    regimes = _split(getattr(args, "regimes", None)) or list(REGIMES)
    bad = [r for r in regimes if r not in REGIMES]
    if bad:
        raise RankingError(f"unknown regime(s) {bad} in --regimes; valid: {', '.join(REGIMES)}")
    tasks = _split(args.tasks) or list(TASKS)
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        raise RankingError(f"unknown task(s) {bad} in --tasks; the ranking grid's tasks: {', '.join(TASKS)}")
    only = _split(args.only) or None
    known = sorted({m for r in REGIMES.values() for m in r.methods})
    if only and any(m not in known for m in only):
        raise RankingError(f"unknown method(s) {[m for m in only if m not in known]} in --only; valid: "
                           f"{', '.join(known)}")
    try:
        seeds = [int(v) for v in _split(getattr(args, "seeds", None))] or [0, 1, 2]
    except ValueError as e:
        raise RankingError(f"--seeds takes integers, e.g. 0,1,2: {e}") from None
    if len(set(seeds)) != len(seeds):
        raise RankingError(f"--seeds {seeds} repeats a seed")
    episodes = args.eval_episodes or 50
    if episodes < 1:
        raise RankingError(f"--eval-episodes {episodes} must be >= 1")
    out = args.out or Path("outputs/reproduce/ranking")
    return Settings(out=Path(out), regimes=[r for r in REGIMES if r in regimes], tasks=[t for t in TASKS if t in tasks],
                    methods=only, seeds=seeds, eval_episodes=episodes, jobs=args.jobs or 2, workers=args.workers or 1,
                    inspect_episodes=getattr(args, "inspect_episodes", None) or 20, extra=list(args.overrides))


# ----------------------------------------------------------------------------------------------
# paths and train runs
# ----------------------------------------------------------------------------------------------
def run_dir(s: Settings, c: Cell) -> Path:
    return s.out / "runs" / c.regime / c.task / c.method / f"s{c.seed}"


def eval_dir(s: Settings, c: Cell, ablation: str = "") -> Path:
    """Where a run's evaluation goes; ``ablation``: a name of :data:`PATH_ABLATIONS` (the same weights)."""
    return s.out / "eval" / c.regime / c.task / (c.method + (f"-{ablation}" if ablation else "")) / f"s{c.seed}"


def inspect_dir(s: Settings, c: Cell) -> Path:
    return s.out / "inspect" / c.regime / c.task / c.method / f"s{c.seed}"


def base_dir(s: Settings) -> Path:
    return s.out / "base"


def base_checkpoint(s: Settings) -> Path:
    return base_dir(s) / "run" / "final"


def train_run(s: Settings, c: Cell) -> TrainRun:
    r = REGIMES[c.regime]
    overrides = [*r.overrides, *method_overrides(c.method), f"seed={c.seed}", "batch_size=32", "overwrite=true",
                 "checkpoint.every=250", "checkpoint.keep_last=1"]  # a cut run continues from its last 250 steps
    if r.from_base:
        overrides.append(f"init_from={base_checkpoint(s)}")
    return TrainRun(c.key, s.out / "data" / c.task, run_dir(s, c), overrides, preset=r.preset, steps=r.steps)


def cell_done(s: Settings, c: Cell) -> bool:
    """Evaluated with these seeds (and, for contextvla, inspected), trained with these settings."""
    run = train_run(s, c)
    saved = read_json(run.run_dir / TRAINING_RECORD) or read_json(eval_dir(s, c) / TRAINING_RECORD)
    if "overrides" not in saved or training_settings(saved["overrides"]) != training_settings(
            train_command(run, run.preset, run.steps, (), s.extra)[4:]):
        return False
    if read_json(eval_dir(s, c) / "results.json").get("seeds") != s.eval_seeds:
        return False
    return c.method != "contextvla" or inspected(s, c)


def inspected(s: Settings, c: Cell) -> bool:
    rec = read_json(inspect_dir(s, c) / "inspect.json")
    masked = read_json(eval_dir(s, c, "m-masked") / "results.json")
    return bool(rec) and masked.get("seeds") == s.eval_seeds


def ablations(c: Cell) -> list[tuple[str, dict[str, Any]]]:
    """The cell's path ablations that change what its run computes (a regime may already have closed a
    path: in ``finetune-via-m`` only ``m-masked`` is new for contextvla, nothing for drop)."""
    return effective_ablations(c.method, "policy.decoder_sees_past=false" in REGIMES[c.regime].overrides)


def missing_ablations(s: Settings, c: Cell) -> list[tuple[str, dict[str, Any]]]:
    return [(name, kw) for name, kw in ablations(c)
            if read_json(eval_dir(s, c, name) / "results.json").get("seeds") != s.eval_seeds]


def evaluate_ablations(s: Settings, c: Cell) -> list[str]:
    """The path ablations not yet on disk, while the checkpoint exists; returns those left undone."""
    ckpt = run_dir(s, c) / "final"
    todo = missing_ablations(s, c)
    if not (ckpt / "model.safetensors").is_file():
        return [name for name, _ in todo]
    for name, kw in todo:
        _evaluate(ckpt, c.task, eval_dir(s, c, name), s, name=name, policy_kwargs=kw)
    return []


# ----------------------------------------------------------------------------------------------
# stages
# ----------------------------------------------------------------------------------------------
def ensure_task_data(s: Settings, task: str) -> Path:
    from ..sim.generate import generate_dataset, read_summary

    path = s.out / "data" / task
    if (path / "meta" / "info.json").is_file():
        got = read_summary(path)
        if (got.get("episodes"), got.get("generation_seed")) != (DEMOS, 0):
            raise RankingError(f"{path} holds {got.get('episodes')} demonstrations "
                               f"(seed {got.get('generation_seed')}), the grid uses {DEMOS} (seed 0): remove it or "
                               "use another --out")
        return path
    print(f"[data] {task}: {DEMOS} demonstrations")
    return generate_dataset(task, DEMOS, path, workers=max(1, s.workers, 2), seed=0, overwrite=True)


def ensure_base(s: Settings) -> Path:
    """The mixture dataset with variants, the single-frame base trained on it, and what it does alone."""
    from ..sim.generate import generate_dataset
    from .experiments import train_runs

    b, root = BASE, base_dir(s)
    data = root / "data"
    if not (base_checkpoint(s) / "model.safetensors").is_file():
        if not (data / "meta" / "info.json").is_file():
            print(f"[base] mixture of {', '.join(b.tasks)}: {b.episodes_per_task} episodes each, variants on")
            generate_dataset(list(b.tasks), b.episodes_per_task, data, workers=2, seed=b.generation_seed,
                             variants=b.variants, overwrite=True)
        run = TrainRun("base", data, root / "run", ["policy.mode=single", "policy.num_frames=1", f"seed={b.seed}",
                                                     "batch_size=32", "overwrite=true"],
                       preset=b.preset, steps=b.steps)
        print(f"[base] training the single-frame base ({b.steps} steps, {b.preset})")
        train_runs([run], preset=b.preset, steps=b.steps, extra=s.extra, jobs=1, threads_per_job=1,
                   check_settings=True)
    for task in s.tasks:  # what the base does by itself, on the canonical tasks
        out = root / "eval" / task
        if read_json(out / "results.json").get("seeds") != s.eval_seeds:
            _evaluate(base_checkpoint(s), task, out, s, name="base")
    return base_checkpoint(s)


def _evaluate(ckpt: Path, task: str, out: Path, s: Settings, name: str, policy_kwargs: dict | None = None) -> None:
    import torch

    from ..eval import compare

    staging = out.parent / f".{out.name}.new"
    if staging.exists():
        shutil.rmtree(staging)
    print(f"  eval {name} on {task}: {s.eval_episodes} episodes, seeds {s.eval_seeds[0]}..{s.eval_seeds[-1]}")
    kw = {"policy_kwargs": policy_kwargs} if policy_kwargs else {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread, as every training job: two on busy cores spin in OpenMP (9x slower)
    try:
        compare([str(ckpt)], task, episodes=s.eval_episodes, seed=s.eval_seeds[0], out_dir=staging, names=[name],
                videos=0, workers=s.workers, progress=True, max_steps=EVAL_MAX_STEPS, **kw)
    finally:
        torch.set_num_threads(threads)
    if out.exists():
        shutil.rmtree(out)
    (staging / name).rename(out)
    shutil.rmtree(staging)


def inspect_run(s: Settings, c: Cell) -> None:
    """``contextvla inspect`` on a contextvla checkpoint, and its success with ``m`` unattendable."""
    ckpt = run_dir(s, c) / "final"
    masked = eval_dir(s, c, "m-masked")
    if read_json(masked / "results.json").get("seeds") != s.eval_seeds:
        _evaluate(ckpt, c.task, masked, s, name="m-masked", policy_kwargs=dict(PATH_ABLATIONS["contextvla"][0][1]))
    out = inspect_dir(s, c)
    if not (out / "inspect.json").is_file():
        cmd = [sys.executable, "-m", "contextvla", "inspect", "--policy", str(ckpt), "--task", c.task,
               "--episodes", str(s.inspect_episodes), "--out", str(out)]
        print(f"  inspect {c.key}")
        done = run_inspect(cmd)
        if done.returncode != 0:
            raise TrainRunError(f"contextvla inspect failed on {ckpt} (exit {done.returncode}):\n{done.stderr[-2000:]}")


def run_inspect(cmd: list[str]) -> subprocess.CompletedProcess:
    """Run ``contextvla inspect`` in a process of its own (a separate function so tests can replace it)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, env=env)


def finish(s: Settings, c: Cell) -> None:
    """Evaluate a trained run (and inspect a contextvla one); called as soon as its training ends. The
    training record is kept beside the evaluation (``results/`` keeps no run directories)."""
    ckpt = run_dir(s, c) / "final"
    if not evaluated(eval_dir(s, c) / "results.json", ckpt, s.eval_seeds):
        if not (ckpt / "model.safetensors").is_file():
            raise RankingError(f"{c.key}: no evaluation and no checkpoint at {ckpt}: train it again (remove "
                               f"{run_dir(s, c)})")
        _evaluate(ckpt, c.task, eval_dir(s, c), s, name=c.method)
    keep_training_record(run_dir(s, c), eval_dir(s, c))  # after the evaluation, which writes a fresh folder
    if c.method == "contextvla" and not inspected(s, c):
        inspect_run(s, c)
    evaluate_ablations(s, c)


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags only ``--protocol ranking`` reads (the shared ones are ``reproduce``'s)."""
    p.add_argument("--regimes", action="append", metavar="A,B",
                   help=f"ranking protocol: only these regimes ({', '.join(REGIMES)})")
    p.add_argument("--seeds", action="append", metavar="0,1,2", help="ranking protocol: training seeds (default 0,1,2)")
    p.add_argument("--inspect-episodes", type=int, help="ranking protocol: expert episodes per `contextvla inspect` "
                                                       "(default 20)")


def describe(s: Settings, cells: list[Cell]) -> str:
    lines = [f"contextvla reproduce --protocol ranking -> {s.out}",
             f"  seeds {s.seeds}, {s.eval_episodes} evaluation episodes per run (seeds {s.eval_seeds[0]}.."
             f"{s.eval_seeds[-1]}), {s.jobs} training job(s) x 1 thread, tasks {', '.join(s.tasks)}"]
    for r in s.regimes:
        g = REGIMES[r]
        lines.append(f"  {r}: {g.note}; {g.steps} steps, preset {g.preset}, methods {', '.join(g.methods)}"
                     + (f", {' '.join(g.overrides)}" if g.overrides else ""))
    if any(REGIMES[r].from_base for r in s.regimes):
        lines.append(f"  base: {asdict(BASE)}")
    lines.append(f"  {len(cells)} run(s), {sum(cell_done(s, c) for c in cells)} already done")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from . import ranking_report
    from .experiments import train_runs

    start = time.perf_counter()
    try:
        s = settings_from_args(args)
        cells = plan(s)
    except RankingError as e:
        print(f"contextvla reproduce: error: {e}", file=sys.stderr)
        return 2
    if args.fresh and s.out.exists():
        shutil.rmtree(s.out)
    print(describe(s, cells))
    if args.dry_run:
        for c in cells:
            run_ = train_run(s, c)
            print(" ".join(["python", *train_command(run_, run_.preset, run_.steps, (), s.extra)[1:]]))
        return 0
    s.out.mkdir(parents=True, exist_ok=True)
    try:
        record = merged_record(read_json(s.out / "protocol.json"), protocol_record(s))
        (s.out / "protocol.json").write_text(json.dumps(record, indent=2) + "\n")
        for task in s.tasks:
            ensure_task_data(s, task)
        if any(REGIMES[r].from_base for r in s.regimes):
            ensure_base(s)
        for c in cells:  # runs finished by an older driver: their training records beside their evaluations
            if (eval_dir(s, c) / "results.json").is_file():
                keep_training_record(run_dir(s, c), eval_dir(s, c))
        todo = [c for c in cells if not cell_done(s, c)]
        by_key = {c.key: c for c in todo}
        gone = {}
        for c in cells:  # finished runs: their path ablations while the checkpoint is still there
            if c.key not in by_key and missing_ablations(s, c) and (lock := claim(run_dir(s, c))) is not None:
                with lock:  # not while another driver sharing --out works on this run
                    gone[c.key] = evaluate_ablations(s, c)
        if any(gone.values()):
            print("  path ablations left out (checkpoint gone): "
                  + "; ".join(f"{k}: {', '.join(v)}" for k, v in gone.items() if v))

        def finished(tr: TrainRun) -> None:
            finish(s, by_key[tr.name])
            ranking_report.write(s.out)

        runs = [train_run(s, c) for c in todo]
        if runs:
            train_runs(runs, preset=runs[0].preset, steps=runs[0].steps, extra=s.extra, jobs=s.jobs,
                       threads_per_job=1, check_settings=True, on_finish=finished)
    except (RankingError, TrainRunError) as e:
        print(f"contextvla reproduce: error: {e}", file=sys.stderr)
        return 2 if isinstance(e, RankingError) else 1
    md = ranking_report.write(s.out)
    print(md)
    print(f"wall time {(time.perf_counter() - start) / 60:.1f} min; files in {s.out}")
    return 0


def protocol_record(s: Settings) -> dict[str, Any]:
    """What the report needs to know about the grid (written next to the runs)."""
    return {"tasks": s.tasks, "regimes": {r: asdict(REGIMES[r]) for r in s.regimes}, "seeds": s.seeds,
            "eval_seeds": [s.eval_seeds[0], s.eval_seeds[-1]], "eval_episodes": s.eval_episodes,
            "base": asdict(BASE), "demos_per_task": DEMOS, "frames": FRAMES, "n": N, "extra_overrides": s.extra,
            "checkout": checkout_id()}


SHARED_KEYS = ("eval_seeds", "eval_episodes", "base", "demos_per_task", "frames", "n", "extra_overrides")


def merged_record(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """The grid's protocol.json after a run on part of it (``--regimes`` / ``--tasks`` / ``--seeds``):
    the union of regimes, tasks, seeds and checkouts, so the report covers every part run so far;
    settings that every cell shares must agree (one grid per ``--out``)."""
    new = json.loads(json.dumps(new))  # compared as protocol.json holds it (lists, not tuples)
    if not old:
        return {**new, "checkouts": [c for c in [new["checkout"]] if c]}
    differ = [k for k in SHARED_KEYS if k in old and old[k] != new[k]]
    if differ:
        raise RankingError("the grid in this --out was run with other settings (" + "; ".join(
            f"{k}: {old[k]} there, {new[k]} now" for k in differ) + "): use another --out or --fresh")
    regimes = {**old.get("regimes", {}), **new["regimes"]}
    tasks = set(old.get("tasks", [])) | set(new["tasks"])
    return {**new, "regimes": {r: regimes[r] for r in [*REGIMES, *sorted(set(regimes) - set(REGIMES))] if r in regimes},
            "tasks": [t for t in TASKS if t in tasks] + sorted(tasks - set(TASKS)),
            "seeds": sorted(set(old.get("seeds", [])) | set(new["seeds"])),
            "checkouts": sorted(set(old.get("checkouts", [])) | {new["checkout"]} - {None})}


__all__ = ["BASE", "REGIMES", "TASKS", "Cell", "RankingError", "Settings", "add_arguments", "plan", "run"]
