"""Experiment orchestration shared by ``contextvla demo`` and ``contextvla reproduce``.

- :class:`TrainRun` + :func:`train_runs`: training runs as ``python -m contextvla train``
  subprocesses, at most ``jobs`` at once (``threads_per_job`` CPU threads each), with one tqdm bar
  per running run read from its ``metrics.jsonl``. A run whose ``final/model.safetensors`` exists
  is skipped (its train time is read back from the json saved next to it); a run interrupted after
  a checkpoint, launched again with the same command, continues from it (``--resume``), so an
  interrupted experiment resumes; a failing run raises :class:`TrainRunError` with its name and log tail.
  Each run is claimed (:func:`claim`: a lock file in its directory) while this process trains and finishes
  it, so several processes may share one output folder: a run another one holds is left to it.
- :func:`keep_training_record`: a copy of a run's training record (its overrides and seconds) beside its
  evaluation, for experiments whose run directories are not kept (``results/``: only records are).
- :func:`rate_cell`: the ``k/n (rate%, CI lo-hi)`` cell of a success-rate summary.
- :func:`plot_training_curves`: the loss curves of several runs in one PNG.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

POLL_S = 2.0  # seconds between two looks at the running processes


class TrainRunError(RuntimeError):
    """A training subprocess failed, or a finished run was trained with other settings."""


@dataclass
class TrainRun:
    """One training run: ``name`` (for bars and errors), its dataset, run directory and overrides."""

    name: str
    data: Path
    run_dir: Path
    overrides: list[str] = field(default_factory=list)  # train-config overrides of this run (``key=value``)
    preset: str | None = None  # this run's train preset and steps (None: the ones train_runs is given)
    steps: int | None = None


def train_command(run: TrainRun, preset: str, steps: int, common: Sequence[str] = (),
                  extra: Sequence[str] = ()) -> list[str]:
    """The ``contextvla train`` command line of ``run`` (later overrides win: common, run, extra)."""
    return [sys.executable, "-m", "contextvla", "train", "--preset", preset, f"dataset.path={run.data}",
            f"output_dir={run.run_dir}", f"steps={steps}", *common, *run.overrides, *extra]


def launch(cmd: list[str], log: Any, env: dict[str, str]) -> subprocess.Popen:
    """Start one training process (a separate function so that tests can replace it)."""
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def evaluated(path: Path, ckpt: Path, seeds: list[int]) -> bool:
    """An evaluation is done when its results.json has these seeds and is newer than the checkpoint."""
    data = read_json(path)
    weights = Path(ckpt) / "model.safetensors"
    return bool(data) and data.get("seeds") == seeds and (not weights.is_file()
                                                         or path.stat().st_mtime >= weights.stat().st_mtime)


TRAINING_RECORD = "train_time.json"  # train_runs' default ``time_name``
LOCATION_KEYS = ("dataset.path", "output_dir", "init_from")  # where a run's files are, not how it trains


def training_settings(overrides: Sequence[str]) -> list[str]:
    """A run's command-line settings without the ones that only say where its files live, so that a record
    still matches its cell after the output folder moved (a fresh clone elsewhere, another --out spelling)."""
    return [o for o in overrides if o.split("=", 1)[0] not in LOCATION_KEYS]


def keep_training_record(run_dir: Path, record_dir: Path) -> dict[str, Any]:
    """Copy ``run_dir``'s training record into ``record_dir`` (kept where the run directory is not: a fresh
    clone then knows how a cell was trained without its checkpoints); returns the record, the kept copy
    when the run directory is gone."""
    src, dst = Path(run_dir) / TRAINING_RECORD, Path(record_dir) / TRAINING_RECORD
    rec = read_json(src)
    if rec and read_json(dst) != rec:
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(json.dumps(rec))
    return rec or read_json(dst)


def is_trained(run_dir: Path) -> bool:
    return (Path(run_dir) / "final" / "model.safetensors").is_file()


LAUNCH_NAME = "train_launch.json"  # the command of the run in progress and its wall seconds so far


def resumable(run_dir: Path, cmd: list[str]) -> float | None:
    """Wall seconds already spent, when an unfinished run with this command left a checkpoint."""
    saved = read_json(Path(run_dir) / LAUNCH_NAME)
    ckpts = Path(run_dir) / "checkpoints"
    has_ckpt = ckpts.is_dir() and any((p / "trainer_state.json").is_file() for p in ckpts.iterdir())
    if saved.get("command") == cmd[4:] and has_ckpt:
        return float(saved.get("seconds", 0.0))
    return None


def _record_launch(run_dir: Path, cmd: list[str], seconds: float) -> None:
    (Path(run_dir) / LAUNCH_NAME).write_text(json.dumps({"command": cmd[4:], "seconds": seconds}))


LOCK_NAME = ".run.lock"


def claim(run_dir: Path) -> Any:
    """This process's exclusive claim on a run (an open, ``flock``-ed file, released by closing it or by the
    process ending), or None when another process holds it: several drivers may share one output folder,
    each run is trained and evaluated by one of them."""
    import fcntl

    run_dir.mkdir(parents=True, exist_ok=True)
    f = open(run_dir / LOCK_NAME, "w")  # noqa: SIM115 (the caller closes it)
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def train_runs(runs: Sequence[TrainRun], *, preset: str, steps: int, common: Sequence[str] = (),
               extra: Sequence[str] = (), jobs: int = 2, threads_per_job: int | None = 1,
               log_name: str = "train.log", time_name: str = "train_time.json",
               check_settings: bool = False,
               on_finish: Callable[[TrainRun], None] | None = None) -> dict[str, float]:
    """Train ``runs`` (at most ``jobs`` processes at once); returns ``{name: train wall seconds}``.

    Each process gets ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` = ``threads_per_job`` (None: left
    as they are) and writes its output to ``<run_dir>/<log_name>``; its wall time goes to
    ``<run_dir>/<time_name>``. With ``check_settings``, that json also records the overrides, and
    reusing a finished run trained with other ones raises (instead of mixing two settings).
    ``on_finish(run)`` is called as soon as a run is trained (or found trained), while the others
    may still be running: e.g. to start evaluating it on the core it frees.
    """
    from tqdm import tqdm

    timings: dict[str, float] = {}
    queue: list[tuple[TrainRun, list[str]]] = []

    def reuse(run: TrainRun, cmd: list[str]) -> bool:
        """A run trained already (by this or another process): check its settings, finish it. False: not trained."""
        if not is_trained(run.run_dir):
            return False
        saved = read_json(run.run_dir / time_name)
        if check_settings and "overrides" in saved and training_settings(saved["overrides"]) != training_settings(
                cmd[4:]):  # after "train"
            raise TrainRunError(
                f"run {run.name!r} in {run.run_dir} was trained with other settings:\n  saved: "
                f"{' '.join(saved['overrides'])}\n  now:   {' '.join(cmd[4:])}\n"
                "use --fresh or another --out to train it again")
        timings[run.name] = saved.get("seconds", float("nan"))
        print(f"  {run.name}: reusing {run.run_dir / 'final'}")
        if on_finish is not None:
            on_finish(run)
        return True

    def taken(run: TrainRun) -> None:
        print(f"  {run.name}: claimed by another process sharing {run.run_dir.parent} (left to it)")

    for run in runs:
        cmd = train_command(run, run.preset or preset, run.steps or steps, common, extra)
        if not is_trained(run.run_dir):
            queue.append((run, cmd))
            continue
        lock = claim(run.run_dir)
        if lock is None:
            taken(run)
            continue
        try:
            reuse(run, cmd)
        finally:
            lock.close()
    if not queue:
        return timings
    env = dict(os.environ)
    if threads_per_job is not None:
        env.update(OMP_NUM_THREADS=str(threads_per_job), MKL_NUM_THREADS=str(threads_per_job))
    jobs = max(1, int(jobs))
    total = tqdm(total=len(queue), desc="training runs", unit="run", position=jobs) if len(queue) > jobs else None
    running: dict[str, tuple[TrainRun, list[str], subprocess.Popen, float, Any, Any, int, float]] = {}
    locks: dict[str, Any] = {}  # the claims of the runs this process trains, held until they are finished
    free_slots = list(range(jobs))
    try:
        while queue or running:
            while queue and free_slots:
                run, cmd = queue.pop(0)
                lock = claim(run.run_dir)
                if lock is None:
                    taken(run)
                    continue
                try:
                    if reuse(run, cmd):  # trained by another process since this one made its plan
                        lock.close()
                        continue
                except BaseException:
                    lock.close()
                    raise
                before = resumable(run.run_dir, cmd)
                log = open(run.run_dir / log_name, "a" if before is not None else "w")  # noqa: SIM115 (closed at the end)
                if before is not None:
                    print(f"  {run.name}: continuing from its latest checkpoint in {run.run_dir}")
                _record_launch(run.run_dir, cmd, before or 0.0)
                slot = free_slots.pop(0)
                bar = tqdm(total=run.steps or steps, desc=f"train {run.name:<10}", position=slot, unit="step")
                proc = launch(cmd + (["--resume"] if before is not None else []), log, env)
                running[run.name] = (run, cmd, proc, time.perf_counter(), log, bar, slot, before or 0.0)
                locks[run.name] = lock
            time.sleep(POLL_S)
            for name in list(running):
                run, cmd, proc, t0, log, bar, slot, before = running[name]
                bar.n = last_step(run.run_dir)
                bar.refresh()
                if proc.poll() is None:
                    _record_launch(run.run_dir, cmd, before + time.perf_counter() - t0)
                    continue
                log.close()
                if proc.returncode != 0:
                    tail = (run.run_dir / log_name).read_text()[-2000:]
                    raise TrainRunError(f"training {name} failed (exit {proc.returncode}); log tail:\n{tail}")
                timings[name] = before + time.perf_counter() - t0
                record: dict[str, Any] = {"seconds": timings[name]}
                if check_settings:
                    record["overrides"] = cmd[4:]
                (run.run_dir / time_name).write_text(json.dumps(record))
                bar.n = run.steps or steps
                bar.close()
                del running[name]
                free_slots.append(slot)
                free_slots.sort()
                if total is not None:
                    total.update(1)
                try:
                    if on_finish is not None:
                        on_finish(run)
                finally:
                    locks.pop(name).close()
    finally:
        for lock in locks.values():
            lock.close()
        for _run, _cmd, proc, _t0, log, bar, _slot, _before in running.values():  # after a failure: stop the others
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
            log.close()
            bar.close()
        if total is not None:
            total.close()
    return timings


def last_step(run_dir: Path) -> int:
    """The last step logged in ``<run_dir>/metrics.jsonl`` (0 when there is none yet)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return 0
    lines = path.read_text().strip().splitlines()
    try:
        return int(json.loads(lines[-1]).get("step", 0)) if lines else 0
    except (ValueError, json.JSONDecodeError):
        return 0


def checkout_id() -> str | None:
    """The short commit of the checkout this code runs from (recorded with results), None outside git."""
    try:
        root = Path(__file__).resolve().parents[3]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        return out.stdout.strip() or None
    except OSError:
        return None


def read_json(path: Path) -> Any:
    """The parsed json file, or ``{}`` when it does not exist."""
    path = Path(path)
    return json.loads(path.read_text()) if path.is_file() else {}


def rate_cell(r: dict, ci: bool = True) -> str:
    """``"9/20 (45%, CI 26-66)"`` (or ``"9/20 (45%)"``) for a ``rate_summary`` dict."""
    if not ci:
        return f"{r['k']}/{r['n']} ({100 * r['rate']:.0f}%)"
    lo, hi = r.get("ci95", [float("nan")] * 2)
    return f"{r['k']}/{r['n']} ({100 * r['rate']:.0f}%, CI {100 * lo:.0f}-{100 * hi:.0f})"


def plot_training_curves(path: Path, run_dirs: Sequence[Path], title: str,
                         labels: Sequence[str] | None = None) -> Path:
    """Loss against step of each run (from its ``metrics.jsonl``) in one log-scale PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, d in enumerate(run_dirs):
        metrics = Path(d) / "metrics.jsonl"
        if not metrics.is_file():
            continue
        recs = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
        recs = [r for r in recs if "loss" in r and "step" in r]
        ax.plot([r["step"] for r in recs], [r["loss"] for r in recs], label=labels[i] if labels else Path(d).name)
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
