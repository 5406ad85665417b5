"""The evaluation harness: run a policy on a task for N seeded episodes and report.

What one evaluation does (see docs/CONTRACTS.md for the env and policy interfaces):

- Episode ``i`` uses seed ``seed + i`` (the same seeds for every policy compared). Before each
  episode the harness seeds Python's, NumPy's and torch's global RNGs with that seed (so a
  stochastic policy, e.g. flow-matching noise, replays identically), calls
  ``env.reset(seed=seed + i)`` and then ``policy.reset()``.
- Every control step it converts the env observation (uint8 HWC images, float state, str task)
  to the policy's (float (1, C, H, W) in [0, 1], (1, S), [task]) and calls
  ``policy.select_action`` -- every step, so frame-history buffering and action-chunk execution
  (``n_action_steps``) run exactly as at deployment. The episode ends when the env reports
  ``terminated`` or ``truncated``, or after ``max_episode_steps`` control steps.
- Before the first episode it checks the env and the policy agree: declared conventions (image
  orientation, gripper sign, action space, fps; :func:`check_conventions`), the action and state
  dimensions, the cameras and image size the policy needs. A mismatch raises
  :class:`IncompatiblePolicyError` naming both sides, instead of a silently wrong success rate.
- Reported: success and partial-success rates with 95% Wilson intervals, mean episode length,
  policy latency per ``select_action`` call (median / p90 over all calls, and over the calls that
  computed a new chunk when the policy exposes its action queue), wall time. Written to
  ``out_dir``: ``results.json``, ``episodes.csv``, ``videos/episode_NNN_seedS.mp4`` for the
  first ``videos`` episodes.
- ``workers > 1`` runs episodes in that many spawned processes (the env and the policy must then
  be given as names/specs or picklable factories, each worker builds its own); results are
  identical to a serial run for policies that are deterministic given the seeded RNGs.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .build import (
    EnvLike,
    PolicyLike,
    seed_everything,  # noqa: F401  (re-exported)
)
from .build import build_env as _build_env
from .build import build_policy as _build_policy
from .build import policy_name as _policy_name  # noqa: F401
from .checks import (  # noqa: F401  (re-exported: the public names of the harness)
    CONVENTION_KEYS,
    STATE_KEY,
    ConventionMismatchError,
    EnvContractError,
    IncompatiblePolicyError,
    _policy_cameras,
    check_compatibility,
    check_conventions,
    check_env_observation,
    conventions_of,
    env_attr,
    env_cameras,
    env_fps,
    env_max_steps,
    to_policy_observation,
)
from .envs import cameras_for_policies, make_env  # noqa: F401  (make_env: re-exported)
from .results import CSV_FIELDS, EpisodeResult, EvalResult, _jsonable, _versions, env_description  # noqa: F401
from .smoothness import action_bounds, action_scale, episode_smoothness
from .video import VideoWriter, view_frame


def _task_name(env: Any, given: str | None) -> str:
    if given:
        return given
    for attr in ("task_name", "name"):
        v = env_attr(env, attr)
        if isinstance(v, str):
            return v
    spec = getattr(env, "spec", None)
    return getattr(spec, "id", None) or type(env).__name__


# ----------------------------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------------------------
def _to_numpy_action(action: Any, dim: int | None) -> np.ndarray:
    if isinstance(action, torch.Tensor):
        action = action.detach().to("cpu", torch.float32).numpy()
    a = np.asarray(action, dtype=np.float32)
    if a.ndim == 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 1 or (dim is not None and a.shape[0] != dim):
        raise IncompatiblePolicyError(f"select_action must return (1, D) with D = {dim}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FloatingPointError(f"the policy returned a non-finite action: {a}")
    return a


def _queue_empty(policy: Any) -> bool | None:
    """Whether the policy will compute a new chunk on this call (None: cannot tell)."""
    q = getattr(policy, "_queue", None)
    if q is None:
        q = getattr(policy, "action_queue", None)
    try:
        return None if q is None else len(q) == 0
    except TypeError:
        return None


# ----------------------------------------------------------------------------------------------
# one episode
# ----------------------------------------------------------------------------------------------
@dataclass
class _Run:
    """Everything an episode needs besides its seed (built once per process)."""

    env: Any
    policy: Any
    max_steps: int
    camera_map: dict[str, str]
    policy_cameras: tuple[str, ...] | None
    image_size: tuple[int, int] | None
    device: Any
    video_cameras: tuple[str, ...]
    fps: float
    video_size: int | None = 256
    check: bool = True
    resize: bool = False
    checked: bool = False


def run_episode(run: _Run, episode: int, seed: int, video_path: Path | None = None
                ) -> tuple[EpisodeResult, list[float], list[float]]:
    """One seeded episode: (result, per-call latencies in ms, latencies of the chunk-computing calls)."""
    env, policy = run.env, run.policy
    shape = getattr(getattr(env, "action_space", None), "shape", None)
    adim = int(shape[0]) if shape else None
    t_start = time.perf_counter()
    seed_everything(seed)
    obs, info = env.reset(seed=seed)
    if not run.checked:
        _first_observation_checks(run, obs, info)
    policy.reset()
    writer = VideoWriter(video_path, run.fps) if video_path is not None else None
    latencies: list[float] = []
    replans: list[float] = []
    executed: list[np.ndarray] = []
    switches: list[int] = []
    reward_sum, terminated, truncated, steps = 0.0, False, False, 0
    try:
        if writer is not None:
            writer.add(view_frame(env, obs, info, run.video_cameras, 0, run.video_size))
        with torch.inference_mode():
            while steps < run.max_steps:
                pobs = to_policy_observation(obs, run.policy_cameras, run.camera_map, run.image_size, run.device)
                will_plan = _queue_empty(policy)
                t0 = time.perf_counter()
                action = _to_numpy_action(policy.select_action(pobs), adim)
                dt = (time.perf_counter() - t0) * 1e3
                latencies.append(dt)
                planned = getattr(policy, "last_call_requested", will_plan)  # the asynchronous runner says
                if planned:
                    replans.append(dt)
                switched = getattr(policy, "chunk_switched", None)  # asynchronous: the new chunk took over here
                if switched if switched is not None else (will_plan and steps > 0):
                    switches.append(steps)
                executed.append(action)
                obs, reward, terminated, truncated, info = env.step(action)
                steps += 1
                reward_sum += float(reward)
                if writer is not None:
                    writer.add(view_frame(env, obs, info, run.video_cameras, steps, run.video_size))
                if terminated or truncated:
                    break
    finally:
        if writer is not None:
            writer.close()
    success = bool(info.get("success", False))
    space, dim = getattr(env, "action_space", None), (executed[0].shape[0] if executed else 0)
    smooth = episode_smoothness(executed, switches, action_scale(space, dim), *action_bounds(space, dim)) \
        if executed else {}
    stats = getattr(policy, "stats", None) if hasattr(policy, "chunk_switched") else None
    delays = (stats or {}).get("delays") or []
    result = EpisodeResult(
        episode=episode, seed=seed, success=success,
        partial_success=bool(info.get("partial_success", False)) or success,
        length=steps, reward=reward_sum, terminated=bool(terminated), truncated=bool(truncated),
        policy_calls=len(latencies),
        latency_median_ms=float(np.median(latencies)) if latencies else float("nan"),
        wall_s=time.perf_counter() - t_start,
        video=str(video_path) if video_path is not None else None,
        starved_steps=int((stats or {}).get("starved_steps", 0)),
        delay_steps_mean=float(np.mean(delays)) if delays else float("nan"),
        **smooth,
    )
    return result, latencies, replans


def _prepare(env: Any, policy: Any, *, check: bool, camera_map: Mapping[str, str] | None, resize: bool,
             max_steps: int | None, video_cameras: str | Sequence[str], device: Any,
             video_size: int | None = 256, strategy: str = "sync", delay_steps: int = 0) -> _Run:
    """The per-process episode settings (the checks needing an observation run on the first reset)."""
    if strategy != "sync":  # the env keeps stepping with the previous chunk while the next one is computed
        from .realtime import simulated_delay_policy

        policy = simulated_delay_policy(policy, strategy, delay_steps)
    env_cams = env_cameras(env)
    p_cams = _policy_cameras(policy)
    size = getattr(getattr(policy, "config", None), "image_size", None)
    if isinstance(video_cameras, str):
        video_cameras = env_cams if video_cameras == "all" else tuple(c.strip() for c in video_cameras.split(","))
    video_cameras = tuple(c for c in video_cameras if c in env_cams) or env_cams[:1]
    limit = env_max_steps(env)
    if max_steps is None:
        if limit is None:
            raise ValueError("the env has no max_episode_steps (attribute, or gymnasium's TimeLimit): pass "
                             "max_steps / --max-steps")
        max_steps = int(limit)
    if device is None:
        device = getattr(policy, "device", None)
        if not isinstance(device, (torch.device, str)):
            device = None
    return _Run(env=env, policy=policy, max_steps=int(max_steps), camera_map=dict(camera_map or {}),
                policy_cameras=p_cams, image_size=tuple(size) if (resize and size is not None) else None,
                device=device, video_cameras=tuple(video_cameras),
                fps=env_fps(env), check=check, resize=resize, video_size=video_size)


def _first_observation_checks(run: _Run, obs: Mapping[str, Any], info: Mapping[str, Any]) -> None:
    env, policy = run.env, run.policy
    env_cams = env_cameras(env, obs)
    check_env_observation(obs, info, env_cams)
    if not run.video_cameras:
        run.video_cameras = env_cams[:1]
    if run.check:
        env_conv, pol_conv = conventions_of(env), conventions_of(policy)
        if not env_conv:
            warnings.warn("the env declares no conventions: nothing to check against the policy", stacklevel=3)
        elif not pol_conv and getattr(policy, "config", None) is not None:
            warnings.warn(f"policy {_policy_name(policy)!r} declares no conventions: they are not checked",
                          stacklevel=3)
        check_conventions(env_conv, pol_conv)
        check_compatibility(env, policy, obs, run.camera_map, run.resize)
    run.checked = True


# ----------------------------------------------------------------------------------------------
# worker processes
# ----------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _worker_init(env: EnvLike, env_kwargs: Mapping[str, Any] | None, policy: PolicyLike,
                 policy_kwargs: Mapping[str, Any] | None, prep: dict[str, Any], threads: int) -> None:
    torch.set_num_threads(max(1, threads))
    e, _ = _build_env(env, env_kwargs)
    p, name = _build_policy(policy, e, prep.get("device"), policy_kwargs)
    _WORKER["run"] = run = _prepare(e, p, **prep)
    _WORKER["meta"] = (name, _task_name(e, env if isinstance(env, str) else None), env_description(e),
                       _policy_info(run.policy, run))


def _worker_episode(episode: int, seed: int, video_path: str | None):
    out = run_episode(_WORKER["run"], episode, seed, Path(video_path) if video_path else None)
    return out, _WORKER["meta"]


# ----------------------------------------------------------------------------------------------
# the entry point
# ----------------------------------------------------------------------------------------------
def evaluate(
    policy: PolicyLike,
    env: EnvLike,
    *,
    episodes: int = 20,
    seed: int = 0,
    out_dir: str | Path | None = None,
    videos: int = 2,
    video_cameras: str | Sequence[str] = "front",
    video_size: int | None = 256,
    max_steps: int | None = None,
    progress: bool = True,
    policy_name: str | None = None,
    task_name: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    policy_kwargs: Mapping[str, Any] | None = None,
    check: bool = True,
    camera_map: Mapping[str, str] | None = None,
    resize: bool = False,
    device: str | torch.device | None = None,
    workers: int = 1,
    strategy: str = "sync",
    delay_steps: int | str = 0,
) -> EvalResult:
    """Evaluate ``policy`` on ``env`` for ``episodes`` episodes with seeds ``seed .. seed + episodes - 1``.

    ``policy``: an object with ``reset()`` / ``select_action(obs)``, a spec string for
    :func:`contextvla.eval.policies.load_policy` (``random``, ``expert``, ``nn:<dataset>``, a
    checkpoint directory), or a factory ``(env) -> policy``. ``env``: a CONTRACTS.md env, a task
    name for :func:`make_env` (with ``env_kwargs``), or a factory ``() -> env``; an env created here
    is closed at the end. ``policy_kwargs`` go to :func:`~contextvla.eval.policies.load_policy` for a
    spec string (``nn:`` options, checkpoint config overrides such as ``n_action_steps``).
    ``video_cameras``: ``"front"``, a comma-separated list, or ``"all"`` (side by side);
    ``video_size``: pixel height of each camera in the videos (rendered larger than the policy's input
    when the env can, with the step and the task's progress written on it; 0 = the observations as the
    policy sees them). ``check=False`` skips the convention/compatibility checks. Files go to
    ``out_dir`` when given.

    ``strategy``: ``"sync"`` (the world waits while a chunk is computed: ``select_action`` every
    step), or asynchronous execution with a simulated delay of ``delay_steps`` control steps
    (checkpoint policies; :mod:`contextvla.eval.realtime`): ``"naive"`` (switch to the new chunk
    when it arrives) or ``"rtc"`` (real-time chunking). ``delay_steps="auto"``: the policy's
    measured latency converted to steps at the env's fps (measured once, before the episodes).
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    # a built-in task renders only the cameras the policy reads (e.g. front only)
    env_kwargs = cameras_for_policies(env, env_kwargs, [policy], camera_map=camera_map, policy_kwargs=policy_kwargs)
    from .realtime import STRATEGIES, resolve_delay

    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    delay_steps, delay_auto = resolve_delay(delay_steps, strategy, policy, env, env_kwargs=env_kwargs, device=device,
                                            policy_kwargs=policy_kwargs, seed=seed, camera_map=camera_map,
                                            resize=resize)
    out = Path(out_dir) if out_dir is not None else None
    seeds = [seed + i for i in range(episodes)]
    video_paths = [
        (out / "videos" / f"episode_{i:03d}_seed{s}.mp4") if (out is not None and i < videos) else None
        for i, s in enumerate(seeds)
    ]
    prep = dict(check=check, camera_map=camera_map, resize=resize, max_steps=max_steps,
                video_cameras=video_cameras, device=device, video_size=video_size, strategy=strategy,
                delay_steps=delay_steps)
    t0 = time.perf_counter()
    results: list[EpisodeResult | None] = [None] * episodes
    all_lat: list[list[float]] = [[] for _ in range(episodes)]
    all_replan: list[list[float]] = [[] for _ in range(episodes)]
    workers = max(1, min(int(workers), episodes))

    if workers == 1:
        e, own_env = _build_env(env, env_kwargs)
        try:
            p, default_name = _build_policy(policy, e, device, policy_kwargs)
            name = policy_name or default_name
            task = _task_name(e, task_name if task_name else (env if isinstance(env, str) else None))
            run = _prepare(e, p, **prep)
            env_info, policy_info = env_description(e), _policy_info(run.policy, run)
            was_training = isinstance(p, torch.nn.Module) and p.training
            if was_training:
                p.eval()  # dropout off etc.; restored below (evaluation in the middle of training)
            bar = _progress(progress, episodes, f"{name} on {task}")
            try:
                for i, s in enumerate(seeds):
                    results[i], all_lat[i], all_replan[i] = run_episode(run, i, s, video_paths[i])
                    _tick(bar, results)
            finally:
                _close(bar)
                if was_training:
                    p.train()
                if run.policy is not p and hasattr(run.policy, "close"):  # the runner wrapped here
                    run.policy.close()
        finally:
            if own_env and hasattr(e, "close"):
                e.close()
    else:
        if not (isinstance(env, str) or (callable(env) and not hasattr(env, "step"))):
            raise ValueError("workers > 1 needs the env as a name or a picklable factory, not an instance")
        if not (isinstance(policy, str) or (callable(policy) and not hasattr(policy, "select_action"))):
            raise ValueError("workers > 1 needs the policy as a spec string or a picklable factory (env) -> policy")
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, (os.cpu_count() or 1) // workers)
        name = policy_name or (policy if isinstance(policy, str) else getattr(policy, "__name__", "policy"))
        task = task_name or (env if isinstance(env, str) else getattr(env, "__name__", "env"))
        meta = None
        bar = _progress(progress, episodes, f"{name} on {task} ({workers} workers)")
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init,
                                 initargs=(env, env_kwargs, policy, policy_kwargs, prep, threads)) as pool:
            futures = {pool.submit(_worker_episode, i, s, str(video_paths[i]) if video_paths[i] else None): i
                       for i, s in enumerate(seeds)}
            for fut in as_completed(futures):
                i = futures[fut]
                (results[i], all_lat[i], all_replan[i]), meta = fut.result()
                _tick(bar, results)
        _close(bar)
        w_name, w_task, env_info, policy_info = meta
        name, task = policy_name or w_name, task_name or w_task
        policy_info = dict(policy_info, workers=workers)

    if delay_auto is not None:
        policy_info = dict(policy_info, delay_auto=delay_auto)
    result = EvalResult(
        task=task, policy=name, seed=seed, episodes=[r for r in results if r is not None],
        latencies_ms=[x for lat in all_lat for x in lat], replan_latencies_ms=[x for r in all_replan for x in r],
        wall_s=time.perf_counter() - t0, env_info=env_info, policy_info=policy_info,
    )
    if out is not None:
        for e in result.episodes:  # relative to out_dir, so that the folder can be moved
            if e.video:
                e.video = Path(e.video).relative_to(out).as_posix()
        result.write(out)
    return result


def _policy_info(policy: Any, run: _Run) -> dict[str, Any]:
    cfg = getattr(policy, "config", None)
    d: dict[str, Any] = {"class": type(policy).__name__, "conventions": conventions_of(policy),
                         "max_steps": run.max_steps, "camera_map": run.camera_map,
                         "resize_to": list(run.image_size) if run.image_size else None}
    for key in ("mode", "decoder_sees_past", "num_frames", "frame_stride", "action_horizon", "n_action_steps",
                "cameras", "image_size"):
        v = getattr(cfg, key, None)
        if v is not None:
            d[key] = list(v) if isinstance(v, tuple) else v
    info = getattr(policy, "describe", None)
    if callable(info):
        d.update(info())
    return d


def _progress(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True)


def _tick(bar: Any, results: list[EpisodeResult | None]) -> None:
    if bar is None:
        return
    done = [r for r in results if r is not None]
    k = sum(r.success for r in done)
    bar.set_postfix_str(f"success {k}/{len(done)}")
    bar.update(1)


def _close(bar: Any) -> None:
    if bar is not None:
        bar.close()
