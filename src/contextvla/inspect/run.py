"""``inspect_checkpoint``: the three measurements on one checkpoint, as the ``inspect.json`` dict.

``inspect.json`` (the source of truth; ``inspect.png`` and the printed summary are drawn from it).
Blocks and heads are string keys; every mean is None where nothing was measured::

    {
      "policy": str,                 # the checkpoint directory as given
      "task": str,                   # built-in task
      "mode": "contextvla",
      "compress_layer": int,         # n: m exists in blocks n .. num_layers - 1
      "num_layers": int,             # backbone blocks the policy runs
      "num_frames": int, "frame_stride": int, "action_head": "flow" | "fast" | "dit",
      "episodes": int,               # expert episodes watched, env seeds seed .. seed + episodes - 1
      "seed": int,
      "every": int,                  # a window was traced every `every` control steps (0, every, ...)
      "max_steps": int | None,       # episode length limit (None: the task's own)
      "windows": {"traced": int, "without_past": int, "with_past": int},
      "expert": {"success": [k, n], "partial_success": [k, n]},   # how far the watched episodes got
      "attention": {                 # mean probability on the m key, blocks >= n
        "<block>": {"<head>": {"current": float, "text": float, "action": float | None,
                               "uniform_current": float, "uniform_text": float, "uniform_action": float | None}}
      },
      "attention_queries": {"windows": int, "windows_without_past": int,
                            "queries": {"current" | "text" | "action": {"<block>": int}}},
      "probe": {
        "label": {"description": str, "classes": [int], "train_counts": {"<class>": int},
                  "test_counts": {"<class>": int}},
        "split": {"train_episodes": [int], "test_episodes": [int]},
        "l2": float,
        "excluded_without_past": int,  # traced windows left out: no valid past frame, no m
        "excluded_unlabelled": int,  # traced windows the task's label leaves out (cue-place: light still on)
        "features": {"m" | "current_block_n" | "current_last_block":
                     {"accuracy", "balanced_accuracy", "majority", "majority_balanced": float | None,
                      "n_train": int, "n_test": int}}
      },
      "drop_eval": null | {          # --eval-episodes N > 0 (contextvla.inspect.ablation.drop_eval)
        "episodes": int, "seed": int, "seeds": [int],
        "as_is" | "drop": {"policy_args": {}, "success": {"k", "n", "rate", "ci95"},
                           "partial_success": {...}, "successes": [bool], "results": "as_is/results.json"},
        "mcnemar_p": float, "discordant": {"as_is_only": int, "drop_only": int}
      }
    }

Meaning of the numbers: :mod:`contextvla.inspect.attention` (what "mass on m" and "uniform" are),
:mod:`contextvla.inspect.probe` (labels, split, metrics), :mod:`contextvla.inspect.rollout` (which
windows), :mod:`contextvla.inspect.ablation` (the success comparison).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .attention import ContextAttention
from .probe import LABELS, class_counts, probe, split_by_episode
from .rollout import EpisodeInspection, new_accumulator, run_episodes
from .trace import FEATURES


class NoContextTokenError(ValueError):
    """The checkpoint's mode has no context token to inspect."""


def require_context_token(mode: str, num_frames: int, where: str = "the checkpoint") -> None:
    if mode != "contextvla":
        raise NoContextTokenError(
            f"{where} has mode={mode!r}, which has no context token m to inspect (only mode='contextvla' "
            "pools the past into m; 'drop' is contextvla without it: inspect the contextvla checkpoint and "
            "compare it with drop through --eval-episodes)")
    if num_frames < 2:
        raise NoContextTokenError(f"{where} has mode='contextvla' with num_frames={num_frames}: no past frame, "
                                  "so no context token m")


def checkpoint_mode(checkpoint: str | Path) -> tuple[str, int]:
    """(mode, num_frames) from a checkpoint's config.json, without loading its weights."""
    path = Path(checkpoint) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a contextvla checkpoint directory")
    cfg = json.loads(path.read_text())
    return str(cfg.get("mode", "contextvla")), int(cfg.get("num_frames", 8))


def _combine(policy: Any, episodes: list[EpisodeInspection]) -> ContextAttention:
    total = new_accumulator(policy)
    for e in episodes:  # in episode order: the sums do not depend on which worker ran what
        total.merge(e.attention)
    return total


def inspect_checkpoint(checkpoint: str | Path, task: str, *, episodes: int = 20, seed: int = 20000, every: int = 5,
                       max_steps: int | None = None, eval_episodes: int = 0, eval_seed: int = 10000,
                       out_dir: str | Path | None = None, workers: int = 1, device: str | None = None,
                       l2: float = 1e-2, progress: bool = True, policy: Any = None,
                       log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Everything ``contextvla inspect`` measures, as the ``inspect.json`` dict (see the module docstring).

    ``policy``: an already loaded ``ContextVLAPolicy`` of ``checkpoint`` (else it is loaded here)."""
    mode, frames = checkpoint_mode(checkpoint)
    require_context_token(mode, frames, f"checkpoint {checkpoint}")
    if episodes < 2:
        raise ValueError(f"episodes={episodes}: the probe needs >= 2 episodes (first half train, second half test)")
    if policy is None:
        from contextvla.policy import ContextVLAPolicy

        policy = ContextVLAPolicy.from_pretrained(checkpoint, map_location=device or "cpu").eval()
    cfg = policy.config
    require_context_token(cfg.mode, cfg.num_frames, f"checkpoint {checkpoint}")
    key = task.replace("_", "-").lower()
    if key not in LABELS:
        raise ValueError(f"unknown task {task!r}: contextvla inspect runs on the built-in tasks ({', '.join(LABELS)})")
    eps = run_episodes(policy, checkpoint, key, episodes=episodes, seed=seed, every=every, max_steps=max_steps,
                       workers=workers, device=device, progress=progress)
    attention = _combine(policy, eps)

    labels = [y for e in eps for y in e.labels]
    ep_of = [e.episode for e in eps for _ in e.labels]
    dims = {"m": cfg.backbone.text.hidden_size, "current_block_n": cfg.backbone.text.hidden_size,
            "current_last_block": cfg.backbone.text.hidden_size}
    features = {name: (np.stack([x for e in eps for x in e.features.get(name, [])]) if labels
                       else np.zeros((0, dims[name]))) for name in FEATURES}
    train, test = split_by_episode(ep_of, episodes)
    without_past = sum(e.windows_without_past for e in eps)
    traced = sum(e.windows for e in eps)
    half = episodes // 2
    report: dict[str, Any] = {
        "policy": str(checkpoint), "task": key, "mode": cfg.mode, "compress_layer": cfg.compress_layer,
        "num_layers": cfg.num_layers, "num_frames": cfg.num_frames, "frame_stride": cfg.frame_stride,
        "action_head": cfg.action_head, "episodes": episodes, "seed": seed, "every": every, "max_steps": max_steps,
        "windows": {"traced": traced, "without_past": without_past, "with_past": traced - without_past},
        "expert": {"success": [sum(e.expert_success for e in eps), len(eps)],
                   "partial_success": [sum(e.expert_partial_success for e in eps), len(eps)]},
        "attention": attention.summary(),
        "attention_queries": attention.counts(),
        "probe": {
            "label": {"description": LABELS[key], "classes": sorted({int(y) for y in labels}),
                      "train_counts": class_counts(labels, train), "test_counts": class_counts(labels, test)},
            "split": {"train_episodes": list(range(half)), "test_episodes": list(range(half, episodes))},
            "l2": l2,
            "excluded_without_past": without_past,
            "excluded_unlabelled": sum(e.windows_unlabelled for e in eps),
            "features": probe(features, labels, ep_of, episodes, l2=l2),
        },
        "drop_eval": None,
    }
    if eval_episodes > 0:
        from .ablation import drop_eval

        if log is not None:
            log(f"evaluating {checkpoint} as-is and with mode=drop on {eval_episodes} episodes (seeds {eval_seed}..)")
        report["drop_eval"] = drop_eval(checkpoint, key, episodes=eval_episodes, seed=eval_seed,
                                        out_dir=Path(out_dir) / "drop_eval" if out_dir is not None else None,
                                        max_steps=max_steps, workers=workers, device=device, progress=progress,
                                        env_kwargs={"image_size": tuple(cfg.image_size)})
    return report
