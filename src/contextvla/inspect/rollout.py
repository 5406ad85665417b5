"""Scripted-expert rollouts on a built-in task, the policy watching every step.

Episode i uses env seed ``seed + i``; before it Python's, NumPy's and torch's RNGs are seeded with
that seed (``contextvla.eval.harness.seed_everything``, as the evaluation harness does), so the
flow head's sampling noise -- and everything else -- replays identically. The expert
(``contextvla.sim.make_expert``) drives; every control step the observation goes to the policy
through the evaluation harness's conversion (``to_policy_observation``) and the policy's own
``push_observation`` -- the frame history ``select_action`` keeps (``contextvla.history``:
``num_frames`` frames ``frame_stride`` steps apart, episode-start padding flagged as the dataset
flags it) -- so the windows are the ones the policy would see at deployment on this trajectory.
Every ``every``-th step (0, every, 2 every, ...) the window is traced
(:func:`contextvla.inspect.trace.trace_window`): its attention on ``m`` is accumulated and its
probe features are kept with the step's phase label (from the info that came with the
observation). Windows without a valid past frame (the first ``frame_stride`` steps) have no ``m``:
they are counted and left out of both. The policy's actions are computed but never executed.

``workers > 1`` runs episodes in spawned processes (each loads the checkpoint and builds its own
env); per-episode results are combined in episode order, so they match a serial run up to float
rounding differences between thread counts.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .attention import ContextAttention
from .probe import phase_label
from .trace import trace_window, window_features


@dataclass
class EpisodeInspection:
    episode: int
    seed: int
    steps: int = 0
    attention: ContextAttention | None = None
    features: dict[str, list[np.ndarray]] = field(default_factory=dict)
    labels: list[int] = field(default_factory=list)
    steps_sampled: list[int] = field(default_factory=list)
    windows: int = 0
    windows_without_past: int = 0
    windows_unlabelled: int = 0
    expert_success: bool = False
    expert_partial_success: bool = False


def new_accumulator(policy: Any) -> ContextAttention:
    cfg = policy.config
    layers = policy.head.suffix_layers(policy.backbone)  # the head's own attention over the prefix, if any
    heads = None if layers is None else layers[0].self_attn.config.num_attention_heads
    return ContextAttention(cfg.num_layers, cfg.compress_layer, cfg.backbone.text.num_attention_heads, heads)


def make_task_env(task: str, policy: Any, max_steps: int | None = None):
    """The built-in task rendering the policy's cameras at the policy's image size."""
    from contextvla import sim

    key = task.replace("_", "-").lower()
    if key not in sim.TASKS:
        raise ValueError(f"unknown task {task!r}: contextvla inspect runs on the built-in tasks "
                         f"({', '.join(sim.TASKS)}), whose scripted experts and phase labels it needs")
    cams = tuple(policy.config.cameras)
    if not set(cams) <= set(sim.CAMERAS):
        raise ValueError(f"the policy reads cameras {list(cams)}; the built-in tasks have {list(sim.CAMERAS)}")
    return sim.make_env(key, image_size=tuple(policy.config.image_size), cameras=cams,
                        max_episode_steps=max_steps)


def check_env(env: Any, policy: Any) -> None:
    """Conventions and dimensions (the harness's checks), before the first episode."""
    from contextvla.eval.checks import IncompatiblePolicyError, check_conventions, conventions_of

    check_conventions(conventions_of(env), conventions_of(policy))
    cfg = policy.config
    if env.action_space.shape[0] != cfg.action_dim:
        raise IncompatiblePolicyError(f"action dimension: env {env.action_space.shape[0]} vs policy {cfg.action_dim}")
    s_dim = env.observation_space["observation.state"].shape[0]
    if s_dim != cfg.state_dim:
        raise IncompatiblePolicyError(f"state dimension: env {s_dim} vs policy {cfg.state_dim}")


@torch.no_grad()
def inspect_episode(policy: Any, env: Any, expert: Any, task: str, episode: int, seed: int,
                    every: int = 5) -> EpisodeInspection:
    """One expert episode with the policy tracing every ``every``-th window (see the module docstring)."""
    from contextvla.eval.build import seed_everything
    from contextvla.eval.checks import to_policy_observation

    cfg = policy.config
    res = EpisodeInspection(episode=episode, seed=seed, attention=new_accumulator(policy))
    seed_everything(seed)
    obs, info = env.reset(seed=seed)
    expert.reset()
    policy.reset()
    key = task.replace("_", "-").lower()
    for t in range(env.max_episode_steps):
        pobs = to_policy_observation(obs, cfg.cameras, None, None, policy.device)
        batch = policy.push_observation(pobs)  # the window select_action would see at this step
        if t % every == 0:
            trace = trace_window(policy, batch)
            res.attention.add(trace.prefix, trace.prefix_calls, trace.suffix_calls, trace.has_past)
            res.windows += 1
            label = phase_label(key, info)
            if not bool(trace.has_past[0]):
                res.windows_without_past += 1
            elif label is None:  # a step the task's label leaves out (cue-place: the light still on)
                res.windows_unlabelled += 1
            else:
                for name, x in window_features(trace, cfg.compress_layer, cfg.num_layers).items():
                    res.features.setdefault(name, []).append(x[0].numpy())
                res.labels.append(label)
                res.steps_sampled.append(t)
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        res.steps = t + 1
        if terminated or truncated:
            break
    res.expert_success = bool(info.get("success", False))
    res.expert_partial_success = bool(info.get("partial_success", False)) or res.expert_success
    return res


# ----------------------------------------------------------------------------------------------
# several episodes, serially or in worker processes
# ----------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _load(checkpoint: str, device: str | None):
    from contextvla.policy import ContextVLAPolicy

    policy = ContextVLAPolicy.from_pretrained(checkpoint, map_location=device or "cpu")
    return policy.eval()


def _worker_init(checkpoint: str, task: str, max_steps: int | None, device: str | None, threads: int) -> None:
    torch.set_num_threads(max(1, threads))
    from contextvla import sim

    policy = _load(checkpoint, device)
    env = make_task_env(task, policy, max_steps)
    _WORKER.update(policy=policy, env=env, expert=sim.make_expert(env), task=task)


def _worker_episode(episode: int, seed: int, every: int) -> EpisodeInspection:
    w = _WORKER
    return inspect_episode(w["policy"], w["env"], w["expert"], w["task"], episode, seed, every)


def run_episodes(policy: Any, checkpoint: str | Path | None, task: str, *, episodes: int, seed: int, every: int,
                 max_steps: int | None = None, workers: int = 1, device: str | None = None,
                 progress: bool = True, on_episode: Callable[[EpisodeInspection], None] | None = None
                 ) -> list[EpisodeInspection]:
    """``episodes`` expert episodes (seeds ``seed + i``), in episode order. ``workers > 1`` needs
    ``checkpoint`` (each worker loads it)."""
    from contextvla import sim

    if episodes < 1 or every < 1:
        raise ValueError(f"episodes={episodes} and every={every} must be >= 1")
    env = make_task_env(task, policy, max_steps)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc=f"inspect on {task}", unit="ep", dynamic_ncols=True)
    results: list[EpisodeInspection | None] = [None] * episodes

    def done(r: EpisodeInspection) -> None:
        results[r.episode] = r
        if on_episode is not None:
            on_episode(r)
        if bar is not None:
            n = sum(len(x.labels) for x in results if x is not None)
            bar.set_postfix_str(f"{n} windows with a past")
            bar.update(1)

    workers = max(1, min(int(workers), episodes))
    try:
        check_env(env, policy)
        if workers == 1:
            expert = sim.make_expert(env)
            for i in range(episodes):
                done(inspect_episode(policy, env, expert, task, i, seed + i, every))
        else:
            if checkpoint is None:
                raise ValueError("workers > 1 needs the checkpoint directory (each worker loads it)")
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            threads = max(1, (os.cpu_count() or 1) // workers)
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init,
                                     initargs=(str(checkpoint), task, max_steps, device, threads)) as pool:
                futures = [pool.submit(_worker_episode, i, seed + i, every) for i in range(episodes)]
                for fut in as_completed(futures):
                    done(fut.result())
    finally:
        env.close()
        if bar is not None:
            bar.close()
    return [r for r in results if r is not None]
