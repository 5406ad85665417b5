"""``contextvla generate``: scripted demonstrations of built-in tasks as a LeRobot v3 dataset.

    contextvla generate --task pnp-twice --episodes 200 --out data/pnp_twice --workers 2 --seed 0
    contextvla generate --task pnp-twice --episodes 200 --out data/pnp_twice_front --cameras front
    contextvla generate --task all --episodes 100 --variants --out data/mix   # 4 tasks x 100, interleaved
"""

from __future__ import annotations

import argparse
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from . import TASKS

    parser.add_argument("--task", required=True,
                        help=f"built-in task ({', '.join(TASKS)}), several separated by commas, or 'all'")
    parser.add_argument("--episodes", type=int, default=200,
                        help="successful episodes to write, per task (default 200)")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument("--workers", type=int, default=2, help="rollout processes (default 2; 1 = in-process)")
    parser.add_argument("--seed", type=int, default=0, help="generation seed (default 0)")
    parser.add_argument("--image-size", type=int, default=64, help="square image size in pixels (default 64)")
    parser.add_argument("--cameras", default="front,wrist",
                        help="cameras to record: front,wrist (default) or front; the dataset (and a policy "
                             "trained on it) has only these")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="override the tasks' episode length")
    parser.add_argument("--variants", action="store_true",
                        help="randomize colours, the front camera's pose, the light and the instruction's wording "
                             "per episode (contextvla.sim.variants); the layouts stay those of the seeds")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from .generate import generate_dataset, read_summary

    t0 = time.perf_counter()
    try:
        path = generate_dataset(
            args.task,
            episodes=args.episodes,
            out=args.out,
            workers=args.workers,
            seed=args.seed,
            image_size=args.image_size,
            cameras=tuple(c.strip() for c in args.cameras.split(",") if c.strip()),
            max_episode_steps=args.max_episode_steps,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            variants=args.variants,
        )
    except (ValueError, FileExistsError) as e:
        print(f"contextvla generate: error: {e}", file=sys.stderr)
        return 2
    s = read_summary(path)
    if len(s["tasks"]) == 1:
        what = f"{s['episodes']} {s['task']} episodes x {s['max_episode_steps']} steps"
    else:
        counts = ", ".join(f"{t} {n}" for t, n in s["episodes_per_task"].items())
        what = f"{s['episodes']} episodes ({counts}) x up to {s['max_episode_steps']} steps"
    print(
        f"wrote {what} ({', '.join(s['cameras'])}{', variants' if s['variants'] else ''}) "
        f"to {path} "
        f"in {time.perf_counter() - t0:.1f} s ({args.workers} workers); "
        f"failed expert episodes discarded: {s['failed_expert_episodes']}"
    )
    return 0
