"""What an evaluation produces: per-episode records and the aggregated, JSON-able result."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checks import conventions_of, env_attr, env_cameras, env_max_steps
from .smoothness import summarize as smoothness_summary
from .stats import latency_summary, rate_summary


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool
    partial_success: bool
    length: int  # control steps the policy took
    reward: float
    terminated: bool
    truncated: bool
    policy_calls: int
    latency_median_ms: float
    wall_s: float
    video: str | None = None  # path relative to the evaluation's out_dir
    # smoothness of the executed actions (eval/smoothness.py: range-normalized, NaN when undefined)
    switch_jump_mean: float = float("nan")
    switch_jump_max: float = float("nan")
    step_jump_mean: float = float("nan")
    jerk_mean: float = float("nan")
    chunk_switches: int = 0
    # asynchronous execution (strategy naive / rtc): steps that held the last action, mean realized delay
    starved_steps: int = 0
    delay_steps_mean: float = float("nan")


CSV_FIELDS = [f.name for f in dataclasses.fields(EpisodeResult)]


@dataclass
class EvalResult:
    task: str
    policy: str
    seed: int
    episodes: list[EpisodeResult]
    latencies_ms: list[float] = field(default_factory=list, repr=False)
    replan_latencies_ms: list[float] = field(default_factory=list, repr=False)
    wall_s: float = 0.0
    env_info: dict[str, Any] = field(default_factory=dict)
    policy_info: dict[str, Any] = field(default_factory=dict)
    out_dir: str | None = None

    @property
    def successes(self) -> list[bool]:
        return [e.success for e in self.episodes]

    @property
    def partial_successes(self) -> list[bool]:
        return [e.partial_success for e in self.episodes]

    @property
    def success_rate(self) -> float:
        return rate_summary(self.successes)["rate"]  # type: ignore[return-value]

    def summary(self) -> dict[str, Any]:
        lengths = [e.length for e in self.episodes]
        return {
            "task": self.task,
            "policy": self.policy,
            "episodes": len(self.episodes),
            "seeds": [e.seed for e in self.episodes],
            "success": rate_summary(self.successes),
            "partial_success": rate_summary(self.partial_successes),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
            "latency_ms": latency_summary(self.latencies_ms),
            "replan_latency_ms": latency_summary(self.replan_latencies_ms) if self.replan_latencies_ms else None,
            "smoothness": smoothness_summary(self.episodes),
            "realtime": self.realtime_summary(),
            "wall_s": self.wall_s,
        }

    def realtime_summary(self) -> dict[str, Any]:
        """How the chunks were executed: strategy and delay (sync: the world waits for every chunk)."""
        info = self.policy_info or {}
        starved = [e.starved_steps for e in self.episodes]
        delays = [e.delay_steps_mean for e in self.episodes if np.isfinite(e.delay_steps_mean)]
        return {"strategy": info.get("strategy", "sync"), "delay_steps": info.get("delay_steps", 0),
                "delay_auto": info.get("delay_auto"),
                "starved_steps_mean": float(np.mean(starved)) if starved else 0.0,
                "realized_delay_mean": float(np.mean(delays)) if delays else None}

    def to_dict(self) -> dict[str, Any]:
        d = self.summary()
        d["env"] = self.env_info
        d["policy_info"] = self.policy_info
        d["versions"] = _versions()
        d["per_episode"] = [dataclasses.asdict(e) for e in self.episodes]
        return d

    def write(self, out_dir: str | Path) -> Path:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(_jsonable(self.to_dict()), indent=2) + "\n")
        with open(out / "episodes.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            w.writeheader()
            for e in self.episodes:
                w.writerow(dataclasses.asdict(e))
        self.out_dir = str(out)
        return out

    def line(self) -> str:
        s = self.summary()
        su, pa, lat = s["success"], s["partial_success"], s["latency_ms"]
        return (f"{self.policy} on {self.task}: success {su['k']}/{su['n']} = {100 * su['rate']:.0f}% "
                f"[{100 * su['ci95'][0]:.0f}, {100 * su['ci95'][1]:.0f}], partial {pa['k']}/{pa['n']} "
                f"[{100 * pa['ci95'][0]:.0f}, {100 * pa['ci95'][1]:.0f}], mean length {s['mean_length']:.1f}, "
                f"latency median {lat['median_ms']:.2f} ms / p90 {lat['p90_ms']:.2f} ms")


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)


def _versions() -> dict[str, str]:
    v = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}
    try:
        import contextvla

        v["contextvla"] = contextvla.__version__
    except Exception:  # pragma: no cover
        pass
    for mod in ("mujoco", "gymnasium", "robosuite"):
        m = __import__("sys").modules.get(mod)
        if m is not None and hasattr(m, "__version__"):
            v[mod] = str(m.__version__)
    v["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "")
    return v


def env_description(env: Any) -> dict[str, Any]:
    space = getattr(env, "action_space", None)
    d: dict[str, Any] = {
        "cameras": list(env_cameras(env)),
        "fps": env_attr(env, "fps"),
        "max_episode_steps": env_max_steps(env),
        "task_description": env_attr(env, "task_description"),
        "conventions": conventions_of(env),
    }
    if space is not None and getattr(space, "shape", None):
        d["action_dim"] = int(space.shape[0])
    extra = env_attr(env, "describe")
    if callable(extra):
        d.update(extra())
    return d


@dataclass
class StoredResult:
    """An evaluation read back from its ``results.json``: what :func:`contextvla.eval.write_comparison`
    reads (``policy``, ``task``, ``episodes``, ``successes``, ``summary()``), so a comparison can be
    built from evaluations that ran at different times or in different processes."""

    data: dict

    KEYS = ("task", "policy", "episodes", "seeds", "success", "partial_success", "mean_length", "latency_ms",
            "replan_latency_ms", "smoothness", "realtime", "wall_s")

    @property
    def policy(self) -> str:
        return self.data["policy"]

    @property
    def task(self) -> str:
        return self.data["task"]

    @property
    def episodes(self) -> list[dict]:
        return self.data.get("per_episode", [])

    @property
    def successes(self) -> list[bool]:
        return [bool(e["success"]) for e in self.episodes]

    def summary(self) -> dict:
        return {k: self.data.get(k) for k in self.KEYS}

    @classmethod
    def load(cls, path: str | Path) -> StoredResult:
        return cls(json.loads(Path(path).read_text()))
