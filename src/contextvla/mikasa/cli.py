"""``contextvla mikasa``: MIKASA-Robo-VLA through its own side environment (``make mikasa``).

    contextvla mikasa probe --benchmark --out outputs/mikasa/probe.json        # which env ids run here
    contextvla mikasa demos --env-id SeqOfColors3-VLA-v0 --episodes 100 --image-size 64 --out data/mikasa-seq3
    contextvla mikasa eval --policy runs/ctx/final --env-id SeqOfColors3-VLA-v0 --episodes 50 --out outputs/mikasa/eval
    contextvla mikasa campaign --out results/mikasa        # demos -> train each method -> eval -> report, resumable

``probe`` creates, resets and steps env ids (``--all``: the 97 registered, ``--benchmark``: the 90 of the
benchmark); ``demos`` runs the benchmark's motion-planning oracle per seed (``--seed`` onwards, until
``--episodes`` succeed or ``--max-attempts``), keeps the raw episodes (``--raw``, default ``OUT.raw``) and
writes them as one LeRobot v3 dataset; ``eval`` serves each ``--policy`` and runs the benchmark-side
client on seeds ``--seed`` + i (default the benchmark's 4242424242 onwards), writing results.json /
episodes.csv / videos per env id and policy, and comparison.md with several policies. Details:
docs/mikasa.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

CAMPAIGN = "contextvla.apps.mikasa_campaign"  # `contextvla mikasa campaign`


def add_arguments(p: argparse.ArgumentParser) -> None:
    import importlib

    campaign = importlib.import_module(CAMPAIGN)  # an application on top of this package: named, not imported
    sub = p.add_subparsers(dest="mikasa_command", metavar="{probe,demos,eval,campaign}", required=True)
    pr = sub.add_parser("probe", help="create / reset / step env ids in the side environment")
    pr.add_argument("env_ids", nargs="*")
    pr.add_argument("--all", action="store_true", help="all 97 registered *-VLA-v0 ids")
    pr.add_argument("--benchmark", action="store_true", help="the benchmark's 90 ids")
    pr.add_argument("--image-size", type=int, default=None)
    pr.add_argument("--out", type=Path, default=None, help="write the records as JSON")
    pr.add_argument("--idle-timeout", type=float, default=300.0)

    de = sub.add_parser("demos", help="oracle demonstrations -> a LeRobot v3 dataset")
    de.add_argument("--env-id", action="append", required=True, help="repeat for a mixture (interleaved)")
    de.add_argument("--episodes", type=int, required=True, help="successful episodes per env id")
    de.add_argument("--seed", type=int, default=0, help="first oracle seed (default 0; evaluation uses 4242424242+)")
    de.add_argument("--max-attempts", type=int, default=None, help="seeds tried per env id (default 2 x episodes)")
    de.add_argument("--image-size", type=int, default=64, help="rendered camera size (default 64; benchmark 128)")
    de.add_argument("--video-pix-fmt", default=None,
                    help="the videos' pixel format (default yuv444p: 4:2:0 smears the colour of 2-3 px cubes)")
    de.add_argument("--out", type=Path, required=True, help="the LeRobot dataset to write")
    de.add_argument("--raw", type=Path, default=None, help="raw episodes folder (default OUT.raw; reused)")
    de.add_argument("--overwrite", action="store_true")
    de.add_argument("--idle-timeout", type=float, default=600.0)

    ev = sub.add_parser("eval", help="evaluate checkpoints (or a running server) on env ids")
    ev.add_argument("--policy", action="append", default=None, metavar="CKPT", help="checkpoint dir; repeat")
    ev.add_argument("--server", default=None, help="ws://HOST:PORT of a running `contextvla serve` instead")
    ev.add_argument("--name", action="append", default=None)
    ev.add_argument("--env-id", action="append", required=True)
    ev.add_argument("--episodes", type=int, default=50, help="episodes per env id (default 50, the benchmark's)")
    ev.add_argument("--seed", type=int, default=None, help="episode i uses SEED + i (default 4242424242)")
    ev.add_argument("--out", type=Path, default=Path("outputs/mikasa/eval"))
    ev.add_argument("--videos", type=int, default=2)
    ev.add_argument("--video-size", type=int, default=256)
    ev.add_argument("--image-size", type=int, default=None, help="render size (default: the policy's)")
    ev.add_argument("--camera-map", default=None, metavar="PCAM=ECAM,...")
    ev.add_argument("--idle-timeout", type=float, default=300.0,
                    help="kill the benchmark side after this many seconds without progress (default 300)")
    ev.add_argument("--max-steps", type=int, default=None,
                    help="end episodes before the benchmark's length (smoke tests only: not comparable numbers)")
    ev.add_argument("--device", default=None)
    ev.add_argument("--no-check", action="store_true")

    ca = sub.add_parser("campaign", help="the methods compared on task families: demos, training, evaluation, report "
                                         "(resumable)", description=campaign.__doc__.split("\n\n")[0])
    campaign.add_arguments(ca)


def _probe(args) -> int:
    from . import catalog, runner

    ids = list(catalog.ENV_IDS if args.all else catalog.BENCHMARK_IDS if args.benchmark else args.env_ids)
    if not ids:
        print("error: name env ids, or --all / --benchmark", file=sys.stderr)
        return 2
    extra = ["--image-size", str(args.image_size)] if args.image_size else []

    def show(rec):
        if rec["kind"] == "probe":
            print(f"{rec['env_id']:42s} {rec['status']:5s} {rec.get('total_s', 0):6.1f} s  "
                  f"{rec.get('error', '')[:110]}", flush=True)

    recs = runner.supervise(ids, lambda left: [*left, *extra], module="probe", idle_timeout=args.idle_timeout,
                            item_of=lambda r: r.get("env_id") if r["kind"] == "probe" else None,
                            fail=lambda i, why: {"kind": "probe", "env_id": i, "status": "error", "stage": "process",
                                                 "error": why}, on_record=show)
    for rec in recs:
        if rec.get("stage") == "process":
            show(rec)
    ok = sum(r["status"] == "ok" for r in recs)
    print(f"{ok}/{len(recs)} env ids created, reset and stepped")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(recs, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


def _demos(args) -> int:
    from .demos import DemoError, make_demos

    try:
        make_demos(args.env_id, args.episodes, args.out, seed=args.seed, max_attempts=args.max_attempts,
                   image_size=args.image_size, raw=args.raw, overwrite=args.overwrite, idle_timeout=args.idle_timeout,
                   pix_fmt=args.video_pix_fmt)
    except DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.code
    return 0


def _eval(args) -> int:
    from ..eval.checks import IncompatiblePolicyError
    from . import catalog
    from .evaluate import evaluate_env, evaluate_many
    from .runner import SideEnvMissing

    if bool(args.policy) == bool(args.server):
        print("error: give --policy CKPT (one or more) or --server URL", file=sys.stderr)
        return 2
    camera_map = dict(p.split("=", 1) for p in args.camera_map.split(",")) if args.camera_map else {}
    kw = dict(episodes=args.episodes, seed=catalog.START_SEED if args.seed is None else args.seed,
              videos=args.videos, video_size=args.video_size, image_size=args.image_size, camera_map=camera_map,
              idle_timeout=args.idle_timeout, device=args.device, check=not args.no_check,
              max_steps=args.max_steps)
    try:
        if args.server:
            res = {e: [evaluate_env(None, e, server=args.server, out_dir=args.out / e / "server",
                                    name=(args.name or ["server"])[0], **kw)] for e in args.env_id}
        else:
            res = evaluate_many(args.policy, args.env_id, out_dir=args.out, names=args.name, **kw)
    except (IncompatiblePolicyError, SideEnvMissing, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for env_id, results in res.items():
        for r in results:
            print(f"{env_id}: {r.line()}")
            for i, why in r.env_info.get("episode_errors", {}).items():
                print(f"  episode {i} failed: {why}")
    print(f"wrote {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    from .runner import SideEnvMissing

    try:
        if args.mikasa_command == "campaign":
            import importlib

            return importlib.import_module(CAMPAIGN).run(args)
        return {"probe": _probe, "demos": _demos, "eval": _eval}[args.mikasa_command](args)
    except SideEnvMissing as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
