"""Evaluate policies on MIKASA-Robo-VLA env ids: our server, the benchmark-side client, our result files.

    from contextvla.mikasa.evaluate import evaluate_env
    res = evaluate_env("runs/ctx/final", "SeqOfColors3-VLA-v0", episodes=50, out_dir="outputs/mikasa/ctx")

For a checkpoint, the policy is checked against the env first (conventions with
``contextvla.eval.check_conventions``, state / action dimensions, cameras) and served in this process
(``contextvla.serve.PolicyServer`` on a free loopback port, noise seed 0 at every episode start); or
``server="ws://HOST:PORT"`` evaluates a ``contextvla serve`` running elsewhere (its metadata is then
checked by the client). The side process (``client.py``) steps the benchmark's env on seeds
``seed + i`` (default the benchmark's 4242424242 onwards); its records become the same
``EvalResult`` the built-in tasks produce: ``results.json``, ``episodes.csv`` and
``videos/episode_NNN_seedS.mp4`` (front | wrist, upscaled, step and success written on them).

Failures never hang the evaluation and never vanish: an env that cannot be created (Vulkan or
assets missing) fails every episode with its error; a side process that prints nothing for
``idle_timeout`` seconds is killed, its episode failed ("no output after N s") and a fresh process
takes the remaining seeds; a server that is gone fails the episode it was in. Each failed episode
counts as a failure (``success`` false) and its reason is in ``results.json`` under
``env.episode_errors`` (episode index -> "env id, seed: reason").
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import catalog, runner

DEFAULT_IDLE_TIMEOUT = 300.0  # env creation (15-30 s) + one slow policy call, on a loaded CPU


def check_policy(policy: Any, env_id: str, camera_map: dict[str, str]) -> None:
    """Raise ``IncompatiblePolicyError`` naming both sides when the policy cannot drive the env."""
    from ..eval.checks import IncompatiblePolicyError, check_conventions

    cfg = policy.config
    check_conventions(catalog.conventions(), {k: v for k, v in vars(cfg.conventions).items()})
    problems = [f"{k} {getattr(cfg, k)} != env {want}" for k, want in
                (("state_dim", catalog.STATE_DIM), ("action_dim", catalog.ACTION_DIM)) if getattr(cfg, k) != want]
    bad = [c for c in cfg.cameras if camera_map.get(c, c) not in catalog.CAMERAS]
    if bad:
        problems.append(f"cameras {bad} are not {env_id}'s {list(catalog.CAMERAS)} (use a camera map)")
    h, w = cfg.image_size
    if h != w:
        problems.append(f"image_size {list(cfg.image_size)}: MIKASA cameras render square images")
    if problems:
        raise IncompatiblePolicyError(f"policy vs {env_id}: " + "; ".join(problems))


@contextlib.contextmanager
def serving(checkpoint: str | Path, device: str | None = None) -> Iterator[tuple[str, Any]]:
    """A checkpoint served on a free loopback port: yields ``(url, policy)``."""
    from ..policy import ContextVLAPolicy
    from ..serve.server import PolicyServer

    policy = ContextVLAPolicy.from_pretrained(checkpoint, map_location=device or "cpu")
    server = PolicyServer(policy, port=0, seed=0, workers=1, max_connections=4)
    server.warmup()
    server.start()
    try:
        yield server.url, policy
    finally:
        server.stop()


def _episode_result(rec: dict[str, Any], index: int) -> Any:
    from ..eval.results import EpisodeResult

    lat = rec.get("latency_ms") or []
    return EpisodeResult(
        episode=index, seed=int(rec["seed"]), success=bool(rec.get("success")) and not rec.get("error"),
        partial_success=bool(rec.get("success")) and not rec.get("error"), length=int(rec.get("length", 0)),
        reward=float(rec.get("reward", 0.0)), terminated=bool(rec.get("terminated")),
        truncated=bool(rec.get("truncated")), policy_calls=int(rec.get("policy_calls", 0)),
        latency_median_ms=float(np.median(lat)) if lat else float("nan"), wall_s=float(rec.get("wall_s", 0.0)))


def write_video(frames_npz: Path, path: Path, fps: float, size: int) -> Path:
    """The client's saved frames as the harness's kind of video: front | wrist, step and success on top."""
    from ..eval.video import VideoWriter, annotate, tile_cameras

    with np.load(frames_npz) as z:
        front, wrist, success = z["front"], z["wrist"], z["success"]
    k = max(1, -(-size // front.shape[1]))
    with VideoWriter(path, fps) as w:
        for t in range(len(front)):
            views = {f"observation.images.{c}": v[t].repeat(k, 0).repeat(k, 1) for c, v in (("front", front),
                                                                                          ("wrist", wrist))}
            w.add(annotate(tile_cameras(views, ("front", "wrist")),
                           [f"step {t}", f"success {'yes' if success[t] else 'no'}"]))
    return path


def evaluate_env(policy: str | Path | None, env_id: str, *, episodes: int = catalog.EPISODES_PER_TASK,
                 seed: int = catalog.START_SEED, out_dir: str | Path | None = None, server: str | None = None,
                 name: str | None = None, videos: int = 2, video_size: int = 256, image_size: int | None = None,
                 camera_map: dict[str, str] | None = None, idle_timeout: float = DEFAULT_IDLE_TIMEOUT,
                 device: str | None = None, check: bool = True, log: Path | None = None,
                 client_module: str = "client", max_steps: int | None = None) -> Any:
    """Evaluate one checkpoint (or a running server) on ``episodes`` seeded episodes of ``env_id``.
    ``client_module``: the side module that runs the episodes (``client.py``; tests substitute a fake env).
    ``max_steps``: end episodes before the benchmark's ``max_episode_steps`` (smoke tests only; recorded)."""
    from ..eval.results import EvalResult

    catalog.check_env_id(env_id)
    camera_map = dict(camera_map or {})
    if (policy is None) == (server is None):
        raise ValueError("give a checkpoint directory or server='ws://HOST:PORT', not both")
    out = Path(out_dir) if out_dir is not None else None
    seeds = [seed + i for i in range(episodes)]
    policy_info: dict[str, Any] = {"server": server or "in-process contextvla serve", "camera_map": camera_map}
    with contextlib.ExitStack() as stack:
        if policy is not None:
            url, pol = stack.enter_context(serving(policy, device))
            if check:
                check_policy(pol, env_id, camera_map)
            cfg = pol.config
            image_size = image_size or int(cfg.image_size[0])
            policy_info.update(checkpoint=str(policy), mode=cfg.mode, num_frames=cfg.num_frames,
                               frame_stride=cfg.frame_stride, n_action_steps=cfg.n_action_steps,
                               cameras=list(cfg.cameras), image_size=list(cfg.image_size))
        else:
            url = server
        image_size = image_size or catalog.BENCHMARK_IMAGE_SIZE
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mikasa_eval_")))
        frames_dir = tmp / "frames"
        index = {s: i for i, s in enumerate(seeds)}
        env_rec: dict[str, Any] = {}

        def argv(left: Sequence[int]) -> list[str]:
            args = [env_id, "--server", url, "--seeds", *map(str, left), "--first-episode", str(index[left[0]]),
                    "--image-size", str(image_size), "--video-dir", str(frames_dir), "--videos", str(videos)]
            if max_steps:
                args += ["--max-steps", str(max_steps)]
            if camera_map:
                args += ["--camera-map", ",".join(f"{a}={b}" for a, b in camera_map.items())]
            return args

        def seen(rec: dict[str, Any]) -> None:
            if rec["kind"] == "env":
                env_rec.update(rec)

        recs = runner.supervise(
            seeds, argv, module=client_module, idle_timeout=idle_timeout, log=log or tmp / "client.log",
            item_of=lambda r: r.get("seed") if r["kind"] == "episode" else None,
            abort=lambda r: r.get("error") if r["kind"] == "env_error" else None,
            fail=lambda s, why: {"kind": "episode", "env_id": env_id, "seed": s, "success": False, "error": why},
            on_record=seen)
        by_seed = {int(r["seed"]): r for r in recs}
        results, errors, latencies = [], {}, []
        for s in seeds:
            rec = by_seed[s]
            ep = _episode_result(rec, index[s])
            if rec.get("error"):
                errors[str(index[s])] = f"{env_id}, seed {s}: {rec['error']}"
            latencies += list(rec.get("latency_ms") or [])
            if out is not None and rec.get("frames") and Path(rec["frames"]).is_file():
                rel = Path("videos") / f"episode_{index[s]:03d}_seed{s}.mp4"
                write_video(Path(rec["frames"]), out / rel, catalog.CONTROL_HZ, video_size)
                ep.video = rel.as_posix()
            results.append(ep)
        wall = sum(e.wall_s for e in results)
    env_info = {"benchmark": "MIKASA-Robo-VLA (mikasa-robo-suite 1.0.0)", "env_id": env_id,
                "family": catalog.family(env_id), "control_mode": catalog.CONTROL_MODE, "image_size": image_size,
                "max_episode_steps": env_rec.get("max_episode_steps"), "task": env_rec.get("task"),
                "conventions": catalog.conventions(), "success": "the benchmark's success_once",
                "max_steps_override": max_steps,
                "episode_errors": errors}
    result = EvalResult(task=env_id, policy=name or (Path(policy).name if policy else server), seed=seed,
                        episodes=results, latencies_ms=latencies, replan_latencies_ms=latencies, wall_s=wall,
                        env_info=env_info, policy_info=policy_info)
    if out is not None:
        result.write(out)
    return result


def evaluate_many(policies: Sequence[str], env_ids: Sequence[str], *, out_dir: str | Path,
                  names: Sequence[str] | None = None, **kwargs: Any) -> dict[str, list[Any]]:
    """Every policy on every env id (same seeds); ``out_dir/<env id>/<policy>/`` and, with several
    policies, ``out_dir/<env id>/comparison.md`` (exact McNemar vs the first, episodes paired by seed)."""
    from ..eval.compare import _slug, _unique, write_comparison

    names = _unique(list(names) if names else [Path(p).parent.name if Path(p).name == "final" else Path(p).name
                                                for p in policies])
    out: dict[str, list[Any]] = {}
    for env_id in env_ids:
        res = [evaluate_env(p, env_id, out_dir=Path(out_dir) / env_id / _slug(n), name=n, **kwargs)
               for p, n in zip(policies, names)]
        if len(res) > 1:
            write_comparison(res, Path(out_dir) / env_id)
        out[env_id] = res
    return out
