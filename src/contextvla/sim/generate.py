"""Parallel generation of scripted demonstrations (one task or a mixture) as a LeRobot v3 dataset.

Worker processes (``multiprocessing``, spawn context, so it is safe on every platform and with
GL contexts) each keep one env and roll out the scripted expert for whole episodes; the parent
hands the finished episodes, in candidate order, to the single :class:`contextvla.data.LeRobotWriter`.

Determinism: candidate episode ``k`` uses the env seed :func:`episode_seed` ``(seed, k)``, and
results are consumed in candidate order, so the dataset is identical for any number of workers.
Only successful expert episodes are kept; the next candidates replace the failed ones (their
number is reported and stored in ``meta/info.json``). Each episode is recorded for the task's
full ``max_episode_steps`` (frame t = the observation before action t); its ``task`` string is
the episode's instruction (``obs["task"]``: a paraphrase with ``variants=True``).

Mixtures: ``task`` may name several tasks (a list, ``"a,b"`` or ``"all"``); ``episodes`` is per
task. The candidates take turns, one of each task per round, and task ``name``'s candidate ``k``
uses the seed :func:`task_episode_seed` ``(seed, name, k)`` (keyed by the name: adding a task does
not change the others' seeds; a single task keeps :func:`episode_seed`). A task stops once it has
its episodes, so the episodes are interleaved across tasks in a fixed order, again identical for
any number of workers. Tasks may have different episode lengths.

    from contextvla.sim.generate import generate_dataset

    if __name__ == "__main__":  # needed in scripts: spawned workers re-import the main module
        generate_dataset("pnp-twice", episodes=200, out="data/pnp_twice", workers=2, seed=0)
        generate_dataset("all", episodes=100, out="data/mix", variants=True)  # 4 x 100 episodes
"""

from __future__ import annotations

import os
import time
import zlib
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

_WORKER_ENV: dict[tuple, Any] = {}


def episode_seed(seed: int, k: int) -> int:
    """The env seed of candidate episode ``k`` for generation seed ``seed`` (a 32-bit integer).

    Hashed (not ``seed + k``) so demonstration seeds do not coincide with the small integer seeds
    an evaluation typically uses.
    """
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def task_episode_seed(seed: int, task: str, k: int) -> int:
    """The env seed of task ``task``'s candidate ``k`` in a mixture (keyed by the task's name)."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(task.encode()), int(k)]).generate_state(1)[0])


def parse_tasks(task: str | Sequence[str]) -> list[str]:
    """``"pnp-twice"``, ``"pnp-twice,clench"``, ``"all"`` or a list -> task names (ValueError names a bad one)."""
    from . import TASKS

    names = [t.strip() for t in task.split(",")] if isinstance(task, str) else [str(t).strip() for t in task]
    names = [t for t in names if t]
    if names == ["all"]:
        return list(TASKS)
    out = []
    for name in names:
        key = name.replace("_", "-").lower()
        if key not in TASKS:
            raise ValueError(f"unknown task {name!r}; valid: {', '.join(TASKS)}, or 'all'")
        if key in out:
            raise ValueError(f"task {name!r} is named twice")
        out.append(key)
    if not out:
        raise ValueError(f"no task given ({task!r}); valid: {', '.join(TASKS)}, or 'all'")
    return out


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    # single-threaded software rendering: faster for 64-px images and no oversubscription
    os.environ.setdefault("LP_NUM_THREADS", "0")


def _get_env(task: str, image_size, cameras: tuple[str, ...], max_episode_steps: int | None, variants: bool):
    key = (task, tuple(np.atleast_1d(image_size)), cameras, max_episode_steps, variants)
    if key not in _WORKER_ENV:
        from . import make_env, make_expert

        for old in _WORKER_ENV.values():
            old[0].close()
        _WORKER_ENV.clear()
        env = make_env(task, image_size=image_size, cameras=cameras, max_episode_steps=max_episode_steps,
                       variants=variants)
        _WORKER_ENV[key] = (env, make_expert(env))
    return _WORKER_ENV[key]


def rollout_expert(
    task: str,
    seed: int,
    image_size: int | tuple[int, int] = 64,
    cameras: tuple[str, ...] = ("front", "wrist"),
    max_episode_steps: int | None = None,
    variants: bool = False,
) -> dict[str, Any]:
    """Roll out the expert for one full episode; returns arrays ready for ``LeRobotWriter.add_episode``.

    Returns ``{"episode": {feature: (T, ...)}, "task": str (the episode's instruction),
    "name": str (the task), "seed": int, "success": bool, "partial_success": bool,
    "success_step": int | None, "length": T}``.
    """
    env, expert = _get_env(task, image_size, tuple(cameras), max_episode_steps, bool(variants))
    obs, info = env.reset(seed=int(seed))
    instruction = obs["task"]
    frames: dict[str, list[np.ndarray]] = {c: [] for c in env.cameras}
    states, actions = [], []
    success_step = None
    for _ in range(env.max_episode_steps):
        action = expert.act(obs)
        for c in env.cameras:
            frames[c].append(obs[f"observation.images.{c}"])
        states.append(obs["observation.state"])
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if info["success"] and success_step is None:
            success_step = env.t
        if terminated or truncated:
            break
    episode = {f"observation.images.{c}": np.stack(frames[c]) for c in env.cameras}
    episode["observation.state"] = np.stack(states).astype(np.float32)
    episode["action"] = np.stack(actions).astype(np.float32)
    return {
        "episode": episode,
        "task": instruction,
        "name": env.name,
        "seed": int(seed),
        "success": bool(info["success"]),
        "partial_success": bool(info["partial_success"]),
        "success_step": success_step,
        "length": len(actions),
    }


def dataset_features(env) -> dict[str, dict[str, Any]]:
    """LeRobot feature dicts for an env's observations and actions."""
    from .base import ACTION_NAMES, STATE_NAMES

    h, w = env.image_hw
    features: dict[str, dict[str, Any]] = {
        f"observation.images.{c}": {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
        for c in env.cameras
    }
    features["observation.state"] = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)}
    features["action"] = {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)}
    return features


def _ordered_results(args_list_iter, workers: int, fn=None):
    """Yield ``fn(*args)`` (default ``rollout_expert``) in submission order, ``workers`` processes in parallel,
    at most ``2 * workers`` tasks ahead. Stopped early (the caller closes the generator once it has enough
    episodes) it waits for the tasks in flight, then closes the pool. It does not ``terminate`` it:
    ``Pool.terminate`` kills workers that may be sending a result, which leaves the result queue's lock held,
    and the pool's shutdown then waits on that lock forever (it hung the test suite on a loaded machine).
    Only an interrupt (Ctrl-C) terminates."""
    fn = rollout_expert if fn is None else fn
    if workers <= 1:  # in this process (its GL settings are left as they are)
        for args in args_list_iter:
            yield fn(*args)
        return
    import multiprocessing as mp

    pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init)
    pending: deque = deque()
    interrupted = False
    try:
        it = iter(args_list_iter)
        for args in it:
            pending.append(pool.apply_async(fn, args))
            if len(pending) >= 2 * workers:
                break
        while pending:
            result = pending.popleft().get()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.apply_async(fn, nxt))
            yield result
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if interrupted:
            pool.terminate()
        else:
            for r in pending:  # at most 2 x workers rollouts: let them finish rather than kill them mid-send
                r.wait()
            pool.close()
        pool.join()


def generate_dataset(
    task: str | Sequence[str],
    episodes: int,
    out: str | Path,
    workers: int = 2,
    seed: int = 0,
    image_size: int | tuple[int, int] = 64,
    cameras: tuple[str, ...] = ("front", "wrist"),
    max_episode_steps: int | None = None,
    overwrite: bool = False,
    max_failures: int | None = None,
    progress: bool = True,
    variants: bool = False,
) -> Path:
    """Write ``episodes`` successful expert demonstrations of each task to ``out``; returns the path.

    ``task``: one built-in task, several (a list or ``"a,b"``) or ``"all"``; ``episodes`` is per
    task. ``variants``: build the envs with ``variants=True`` (colours, camera, light, paraphrased
    instructions; :mod:`contextvla.sim.variants`). ``max_failures`` (default ``max(10, episodes)``,
    per task): give up (RuntimeError) after this many failed expert episodes of a task. A summary
    (tasks, seeds kept, failed expert episodes, ...) is stored in ``meta/info.json`` (see
    :func:`read_summary`).
    """
    from contextvla.data import LeRobotWriter

    from . import make_env

    tasks = parse_tasks(task)
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    max_failures = max(10, episodes) if max_failures is None else max_failures
    cameras = tuple(cameras)
    if not cameras:
        raise ValueError("cameras is empty: record at least one camera (front, or front and wrist)")
    steps: dict[str, int] = {}
    for name in tasks:
        probe = make_env(name, image_size=image_size, cameras=cameras, max_episode_steps=max_episode_steps)
        steps[name] = probe.max_episode_steps
        if name == tasks[0]:
            features, conventions, probe_hw = dataset_features(probe), dict(probe.conventions), probe.image_hw
        probe.close()

    single = len(tasks) == 1
    seed_of = (lambda name, k: episode_seed(seed, k)) if single else (lambda name, k: task_episode_seed(seed, name, k))
    t0 = time.perf_counter()
    kept: dict[str, list[int]] = {name: [] for name in tasks}
    failed: dict[str, list[int]] = {name: [] for name in tasks}
    success_steps: dict[str, list[int]] = {name: [] for name in tasks}
    order: list[tuple[str, int]] = []  # (task, seed) of the dataset's episodes, in order
    done: set[str] = set()  # tasks with all their episodes (read by the candidate stream: skips them)

    def candidates():
        # round k: candidate k of every task still short (a skipped candidate's result would be unused)
        for k in range(episodes + max_failures):
            for name in tasks:
                if name not in done:
                    yield (name, seed_of(name, k), image_size, cameras, max_episode_steps, bool(variants))

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes * len(tasks), desc=f"generate {','.join(tasks)}", unit="ep")
    results = _ordered_results(candidates(), workers)
    with LeRobotWriter(
        out,
        fps=int(conventions["fps"]),
        features=features,
        robot_type="contextvla_sim_gantry",
        conventions=conventions,
        overwrite=overwrite,
    ) as writer:
        try:
            for result in results:
                name = result["name"]
                if name in done:  # submitted ahead before the task completed
                    continue
                if not result["success"]:
                    failed[name].append(result["seed"])
                    if bar is not None:
                        bar.set_postfix(failed=sum(map(len, failed.values())))
                    continue
                writer.add_episode(result["episode"], task=result["task"])
                kept[name].append(result["seed"])
                order.append((name, result["seed"]))
                success_steps[name].append(result["success_step"])
                if bar is not None:
                    bar.update(1)
                if len(kept[name]) == episodes:
                    done.add(name)
                    if len(done) == len(tasks):
                        break
        finally:
            results.close()  # stops the worker pool
            if bar is not None:
                bar.close()
        short = [name for name in tasks if len(kept[name]) < episodes]
        if short:
            raise RuntimeError("; ".join(
                f"{name}: only {len(kept[name])} of {episodes} expert episodes succeeded "
                f"({len(failed[name])} failures, limit {max_failures})" for name in short))
        per_task = {name: {
            "episodes": len(kept[name]),
            "episode_seeds": kept[name],
            "failed_expert_episodes": len(failed[name]),
            "failed_seeds": failed[name],
            "max_episode_steps": steps[name],
            "mean_success_step": float(np.mean(success_steps[name])),
        } for name in tasks}
        all_failed = [s for name in tasks for s in failed[name]]
        summary = {
            "task": ",".join(tasks),  # the task's name for one task
            "tasks": tasks,
            "episodes": len(order),  # in all (per task: episodes_per_task)
            "episodes_per_task": {name: len(kept[name]) for name in tasks},
            "failed_expert_episodes": len(all_failed),
            "failed_seeds": all_failed,
            "episode_seeds": [s for _, s in order],
            "episode_tasks": [name for name, _ in order],
            "per_task": per_task,
            "generation_seed": int(seed),
            "seeding": "episode_seed(seed, k)" if single else "task_episode_seed(seed, task, k)",
            "variants": bool(variants),
            "image_size": list(probe_hw),
            "cameras": list(cameras),
            "max_episode_steps": max(steps.values()),  # the longest task's (per task: per_task)
            "mean_success_step": float(np.mean([s for name in tasks for s in success_steps[name]])),
            "expert": "scripted waypoint expert (contextvla.sim.experts)",
            "rollout_seconds": round(time.perf_counter() - t0, 2),
            "workers": int(workers),
        }
        writer.extra_metadata["sim"] = summary  # stored in meta/info.json at finalize (end of `with`)
    return Path(writer.root)


def read_summary(root: str | Path) -> dict[str, Any]:
    """The generation summary stored in a generated dataset's ``meta/info.json``.

    Keys: ``task`` (the task, or the tasks joined by commas), ``tasks``, ``episodes`` (in all),
    ``episodes_per_task``, ``episode_seeds`` / ``episode_tasks`` (per dataset episode, in order),
    ``per_task`` (each task's episodes, seeds, failures, ``max_episode_steps``, mean success step),
    ``failed_expert_episodes``, ``failed_seeds``, ``generation_seed``, ``variants``, ``image_size``,
    ``cameras``, ``max_episode_steps`` (the longest task's), ``mean_success_step``, ...
    """
    import json

    from contextvla.data.format import EXTRA_KEY, INFO_PATH

    info = json.loads((Path(root) / INFO_PATH).read_text())
    return dict(info.get(EXTRA_KEY, {}).get("sim", {}))
