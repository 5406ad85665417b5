"""What the trainer does when its input or its arithmetic goes wrong (``docs/reliability.md``).

- :func:`verify_for_run`: the cheap ``dataset verify`` check before the model is built; errors stop
  the run with the whole report, or with ``dataset.skip_bad_episodes=true`` the episodes they name
  are left out (a notice lists them).
- :class:`NonFiniteSteps`: a NaN/inf loss or gradient norm skips that optimizer step and is counted;
  ``max_nonfinite_steps`` in a row stop the run, with the offending batches (sample index, episode,
  frame) written to ``<run>/nonfinite_batches.json`` and named in the error.
- :func:`data_load_error`: a failure while loading a batch (an exception in ``__getitem__``, in a
  DataLoader worker or not, a worker that died or timed out) stops the run naming the step, the
  batch and its samples (episode, frame, files) instead of a bare traceback or a hang.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import DataLoadError, NonFiniteLossError, TrainError

NONFINITE_NAME = "nonfinite_batches.json"


# ----------------------------------------------------------------------------------------------
# the dataset, before the model is built
# ----------------------------------------------------------------------------------------------
def _local_root(meta: Any, cfg: Any, keys: list[str]) -> Path:
    if getattr(meta, "repo_id", None) is None:
        return Path(meta.root)
    from ..data.reader import resolve_root  # a hub dataset: what the reader would download anyway

    return resolve_root(meta.repo_id, cfg.dataset.revision,
                        allow_patterns=["meta/*", "data/*", *[f"videos/{k}/*" for k in keys]])


def verify_for_run(cfg: Any, meta: Any, policy_config: Any) -> tuple[list[int] | None, list[str]]:
    """(episodes to train on, or None for ``dataset.episodes`` as configured; notices to print).

    Checks the features the policy reads (its cameras, state, action). Raises :class:`TrainError`
    with the report when the dataset has errors, unless ``dataset.skip_bad_episodes`` can avoid them."""
    from ..data import format as fmt
    from ..data.verify import verify_dataset
    from ..data.verify_report import format_ranges

    d = cfg.dataset
    if not d.verify:
        return None, []
    cams = [meta.camera_key(c) for c in policy_config.cameras if c in meta.cameras or c in meta.camera_keys]
    keys = [*cams, fmt.STATE_KEY, fmt.ACTION_KEY]
    report = verify_dataset(_local_root(meta, cfg, cams), keys=keys)
    if report.ok:
        return None, []
    everything = [int(e) for e in meta.episodes["episode_index"]]
    wanted = [int(e) for e in d.episodes] if d.episodes is not None else everything
    bad = [e for e in wanted if e in set(report.bad_episodes())]
    fatal = report.fatal()
    head = f"dataset {d.path!r} failed the start-up check (nothing was trained):\n{report.format(limit=30)}\n"
    if fatal:
        raise TrainError(head + f"{len(fatal)} of these concern the whole dataset (no episode can be skipped to avoid "
                         f"them); fix the dataset (`contextvla dataset verify {d.path}` lists every problem) or set "
                         "dataset.verify=false to train anyway")
    if not d.skip_bad_episodes:
        raise TrainError(head + f"fix the dataset, or set dataset.skip_bad_episodes=true to train without the "
                         f"{len(bad)} episode(s) with errors ({format_ranges(bad)}; {len(wanted) - len(bad)} of "
                         f"{len(wanted)} would remain)")
    keep = [e for e in wanted if e not in set(bad)]
    if not keep:
        raise TrainError(head + f"every one of the {len(wanted)} episode(s) has errors: nothing left to train on")
    lines = [p.line() for p in report.errors if set(p.episodes or []) & set(bad)]
    shown = "".join(f"\n  {line}" for line in lines[:20])
    shown += f"\n  ... and {len(lines) - 20} more" if len(lines) > 20 else ""
    return keep, [f"dataset.skip_bad_episodes: training on {len(keep)} of {len(wanted)} episodes; skipped "
                  f"{len(bad)} with errors: {format_ranges(bad, limit=50)} ({report.summary()}):{shown}"]


def unreadable_report(path: str | None) -> str:
    """The verify report of a local dataset the reader could not open (appended to its error)."""
    if not path or not Path(path).is_dir():
        return ""
    from ..data.verify import verify_dataset

    try:
        report = verify_dataset(path)
    except Exception:  # pragma: no cover - the check itself must never hide the reader's error
        return ""
    return "\n" + report.format(limit=30) if report.problems else ""


# ----------------------------------------------------------------------------------------------
# non-finite steps
# ----------------------------------------------------------------------------------------------
def batch_where(batch: dict[str, Any], losses: Any = None) -> dict[str, Any]:
    """The bookkeeping of a batch (``index``, ``episode_index``, ``frame_index`` lists) as plain data."""
    out: dict[str, Any] = {}
    for key in ("index", "episode_index", "frame_index"):
        value = batch.get(key) if isinstance(batch, dict) else None
        if value is not None and hasattr(value, "tolist"):
            out[key] = value.tolist()
    return out


class NonFiniteSteps:
    """Counts skipped steps; raises :class:`NonFiniteLossError` at ``limit`` in a row."""

    def __init__(self, limit: int, run_dir: Path, rank: int = 0, world_size: int = 1):
        self.limit, self.run_dir = int(limit), Path(run_dir)
        self.rank, self.world_size = rank, world_size
        self.total = 0
        self.streak: list[dict[str, Any]] = []

    @property
    def path(self) -> Path:
        suffix = "" if self.rank == 0 else f".rank{self.rank}"
        return self.run_dir / NONFINITE_NAME.replace(".json", f"{suffix}.json")

    def ok(self) -> None:
        self.streak = []

    def skipped(self, step: int, total_steps: int, record: dict[str, Any], last_checkpoint: Any) -> str:
        """Record a skipped step; returns the log line, or raises when the streak reaches the limit."""
        self.total += 1
        self.streak.append({"step": step, **record})
        where = _describe(record.get("micro_batches", []))
        if len(self.streak) < self.limit:
            return (f"step {step}: {record['reason']}; the optimizer step was skipped ({len(self.streak)} in a row, "
                    f"{self.total} in this run; max_nonfinite_steps={self.limit} in a row stop it){where}")
        first = self.streak[0]["step"]
        data = {"stopped_at_step": step, "max_nonfinite_steps": self.limit, "rank": self.rank,
                "world_size": self.world_size, "last_checkpoint": str(last_checkpoint) if last_checkpoint else None,
                "steps": self.streak}
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")
        many = (f"; {len(self.streak)} optimizer steps in a row were non-finite (steps {first}-{step}, "
                f"max_nonfinite_steps={self.limit})") if len(self.streak) > 1 else ""
        raise NonFiniteLossError(step, f"{record['reason']} at step {step} of {total_steps}{many}; training stopped, "
                                 f"these steps were not applied or saved (last checkpoint: {last_checkpoint or 'none'})"
                                 f"{where}; every offending batch: {self.path}")


def _describe(micro_batches: list[dict[str, Any]]) -> str:
    """``; batch: episodes [1, 1], frames [7, 8]`` for the (first) offending micro-batch."""
    for mb in micro_batches:
        if "episode_index" in mb and "frame_index" in mb:
            pairs = list(zip(mb["episode_index"], mb["frame_index"]))
            shown = ", ".join(f"episode {e} frame {f}" for e, f in pairs[:8])
            more = f", ... ({len(pairs)} samples)" if len(pairs) > 8 else ""
            return f"; offending batch (micro-batch {mb.get('micro', 0)}): {shown}{more}"
    return ""


def _jsonable(x: Any) -> Any:
    return float(x) if hasattr(x, "__float__") else str(x)


# ----------------------------------------------------------------------------------------------
# data loading
# ----------------------------------------------------------------------------------------------
def _original_message(e: BaseException) -> str:
    """The worker's own error line (a DataLoader re-raises it with the worker's traceback as text)."""
    text = str(e).strip()
    if "Original Traceback" in text:
        last = text.splitlines()[-1]
        return last.split(": ", 1)[1] if ": " in last else last
    from ..data.format import SampleError

    return text if isinstance(e, (TrainError, SampleError)) else f"{type(e).__name__}: {text}"


def data_load_error(e: BaseException, step: int, position: int, sampler: Any, dataset: Any) -> DataLoadError:
    """The error to stop with when loading the batch at data ``position`` for optimizer step ``step`` failed."""
    from ..data.format import SampleError

    cause = _original_message(e)
    if isinstance(e, SampleError) or "SampleError" in str(e).splitlines()[0]:
        return DataLoadError(step, f"step {step}: loading a training batch failed: {cause}")
    samples = ""
    try:
        lo = sampler.rank * sampler.per_device_batch
        idx = sampler.global_indices(position)[lo:lo + sampler.per_device_batch]
        info = [dataset.sample_info(i) for i in idx] if hasattr(dataset, "sample_info") else None
        if info:
            samples = "; the batch's samples: " + ", ".join(
                f"{i['sample']} (episode {i['episode_index']} frame {i['frame_index']})" for i in info[:16])
        else:
            samples = f"; the batch's samples: {idx[:16]}"
    except Exception:  # pragma: no cover - best effort
        pass
    return DataLoadError(step, f"step {step}: the data loader failed while loading batch {position} ({cause}){samples} "
                         "(with DataLoader workers a prefetched batch may be the one that failed; "
                         "dataset.num_workers=0 loads in this process and names the exact sample)")
