"""``contextvla eval``: evaluate one policy, or compare several on the same seeds.

    contextvla eval --task pnp-twice --policy expert --episodes 20 --out outputs/eval/expert
    contextvla eval --task pnp-twice --policy expert --policy random --policy nn:data/pnp \\
        --policy runs/ctx/checkpoint --episodes 20 --seed 0 --out outputs/eval/cmp --videos 2
    contextvla eval --task libero_spatial:0 --policy runs/libero/checkpoint --episodes 50 --resize
    contextvla eval --env my_robot.envs:make_env --env-arg size=64 --policy runs/mine/final --episodes 20

``--policy`` is ``expert``, ``random``, ``nn:<LeRobot dataset dir>`` (the last-frame nearest-
neighbour baseline) or a checkpoint directory; give it several times for comparison mode
(one Markdown table + a bar chart with 95% intervals, every policy on the same seeds). ``--env``
evaluates in your own environment instead of a built-in task (see :mod:`contextvla.eval.envs`), with
the same seeds, statistics, videos and comparison outputs.

Inference delay (checkpoints; ``contextvla.eval.realtime``)::

    contextvla eval --task pnp-twice --policy runs/ctx/final --strategy sync --strategy naive --strategy rtc \
        --delay-steps 0 --delay-steps 2 --delay-steps 4 --delay-steps 8 --episodes 20 --out outputs/eval/delay

runs every strategy at every delay (``sync`` once) and writes ``realtime.md`` / ``realtime.json`` /
``realtime.png`` next to one comparison folder per cell; ``--delay auto`` uses the measured latency.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any


def _kv(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        value = json.loads(v)
    except json.JSONDecodeError:
        value = v
    return k.strip(), value


def _camera_map(text: str) -> dict[str, str]:
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        if "=" not in part:
            raise argparse.ArgumentTypeError(f"--camera-map: expected POLICY_CAM=ENV_CAM[,...], got {part!r}")
        a, b = part.split("=", 1)
        out[a.strip()] = b.strip()
    return out


def _delay(text: str) -> int | str:
    if text == "auto":
        return "auto"
    try:
        d = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of control steps or 'auto', got {text!r}") from None
    if d < 0:
        raise argparse.ArgumentTypeError(f"a delay must be >= 0 control steps, got {d}")
    return d


def add_arguments(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--task",
                       help="built-in task (pnp-twice, cover-stack, clench, pick-place, cue-place) "
                            "or libero_<suite>[:<task id>]")
    where.add_argument("--env", metavar="MODULE:CALLABLE",
                       help="your own env: package.module:callable returning a gymnasium env that follows "
                            "docs/CONTRACTS.md (called with the --env-arg values as keyword arguments)")
    p.add_argument("--policy", action="append", required=True, metavar="SPEC",
                   help="expert | random | nn:<dataset dir> | <checkpoint dir>; repeat to compare")
    p.add_argument("--name", action="append", default=None, metavar="NAME",
                   help="display name per --policy (same order)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per policy (default 20)")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED + i (default 0)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default outputs/eval/<task>)")
    p.add_argument("--videos", type=int, default=2, help="mp4 videos of the first N episodes (default 2)")
    p.add_argument("--video-cameras", default="front", help="front | wrist | front,wrist | all (side by side)")
    p.add_argument("--video-size", type=int, default=256,
                   help="pixel height of each camera in the videos, rendered apart from what the policy sees, "
                        "with step and progress written on it (default 256; 0 = the policy's own images)")
    p.add_argument("--max-steps", type=int, default=None, help="override the task's episode length")
    p.add_argument("--image-size", type=int, default=None, help="env image size (square)")
    p.add_argument("--env-arg", action="append", type=_kv, default=[], metavar="KEY=VALUE",
                   help="extra env constructor argument (JSON value), e.g. fast_render=true; with --env, a keyword "
                        "argument of the callable")
    p.add_argument("--policy-arg", action="append", type=_kv, default=[], metavar="KEY=VALUE",
                   help="option for every nn:/checkpoint policy (JSON value): nn: use_state=false, chunk=10, "
                        "n_action_steps=5; checkpoint: config overrides, e.g. n_action_steps=1")
    p.add_argument("--camera-map", type=_camera_map, default=None, metavar="PCAM=ECAM,...",
                   help="policy camera name -> env camera name, e.g. base_0_rgb=front,left_wrist_0_rgb=wrist")
    p.add_argument("--resize", action="store_true", help="resize env images to the policy's image size")
    p.add_argument("--device", default=None, help="torch device for checkpoints (default cpu)")
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel processes (default 1)")
    p.add_argument("--streaming", action="store_true",
                   help="run checkpoints through the cross-step cache (StreamingPolicy), as deployed: same "
                        "actions, deployment latency")
    p.add_argument("--strategy", action="append", choices=("sync", "naive", "rtc"), default=None,
                   help="chunk execution: sync (the world waits for the policy, default), naive (the env keeps "
                        "executing the previous chunk during the delay, then switches), rtc (the same with "
                        "real-time chunking); repeat to compare")
    p.add_argument("--delay-steps", "--delay", dest="delay_steps", action="append", type=_delay, default=None,
                   metavar="D|auto", help="inference delay in control steps for naive/rtc (simulated exactly: the "
                                          "chunk computed at the request is applied D steps later); 'auto' = the "
                                          "measured latency at the task's fps; repeat for several delays")
    p.add_argument("--no-check", action="store_true", help="skip the env/policy convention checks")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from .compare import compare
    from .envs import is_env_spec
    from .harness import EnvContractError, IncompatiblePolicyError, evaluate

    env_kwargs = dict(args.env_arg or [])
    if args.image_size is not None:
        env_kwargs["image_size"] = args.image_size
    task = args.task or args.env
    if args.env is not None and not is_env_spec(args.env):
        print(f"error: --env {args.env!r}: expected package.module:callable (e.g. my_robot.envs:make_env)",
              file=sys.stderr)
        return 2
    out = args.out or Path("outputs") / "eval" / re.sub(r"[^A-Za-z0-9._-]+", "_", task)
    if args.name is not None and len(args.name) != len(args.policy):
        print(f"error: {len(args.name)} --name for {len(args.policy)} --policy", file=sys.stderr)
        return 2
    common = dict(episodes=args.episodes, seed=args.seed, videos=args.videos, video_cameras=args.video_cameras,
                  video_size=args.video_size,
                  max_steps=args.max_steps, progress=not args.no_progress, check=not args.no_check,
                  camera_map=args.camera_map, resize=args.resize,
                  policy_kwargs=dict(args.policy_arg or []) | ({"streaming": True} if args.streaming else {}),
                  device=args.device, workers=args.workers)
    strategies = args.strategy or ["sync"]
    delays = args.delay_steps or [0]
    try:
        if strategies != ["sync"] or delays != [0]:
            from .grid import realtime_grid

            if strategies == ["sync"]:
                print("error: --delay-steps applies to --strategy naive / rtc (sync waits for every chunk)",
                      file=sys.stderr)
                return 2
            realtime_grid(args.policy, task, strategies=strategies, delays=delays, out_dir=out,
                          names=args.name, env_kwargs=env_kwargs, task_name=task, **common)
            print((out / "realtime.md").read_text())
            print(f"wrote {out / 'realtime.md'}, {out / 'realtime.png'}, {out / 'realtime.json'} and one comparison "
                  f"folder per strategy and delay in {out}")
        elif len(args.policy) == 1:
            res = evaluate(args.policy[0], task, out_dir=out, env_kwargs=env_kwargs,
                           policy_name=args.name[0] if args.name else None, task_name=task, **common)
            print(res.line())
            print(f"wrote {out / 'results.json'}, {out / 'episodes.csv'}"
                  + (f", {min(args.videos, args.episodes)} video(s) in {out / 'videos'}" if args.videos else ""))
        else:
            compare(args.policy, task, out_dir=out, env_kwargs=env_kwargs, names=args.name,
                    task_name=task, **common)
            print((out / "comparison.md").read_text())
            print(f"wrote {out / 'comparison.md'}, {out / 'comparison.png'} and one folder per policy in {out}")
    except IncompatiblePolicyError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (FileNotFoundError, KeyError, ValueError, ImportError, EnvContractError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
