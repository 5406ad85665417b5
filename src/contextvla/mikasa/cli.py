"""``contextvla mikasa``: MIKASA-Robo-VLA through its own side environment (``make mikasa``).

    contextvla mikasa probe --benchmark --out outputs/mikasa/probe.json        # which env ids run here
    contextvla mikasa demos --env-id SeqOfColors3-VLA-v0 --episodes 100 --image-size 64 --out data/mikasa-seq3
    contextvla mikasa eval --policy runs/ctx/final --env-id SeqOfColors3-VLA-v0 --episodes 50 --out outputs/mikasa/eval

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
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="mikasa_command", metavar="{probe,demos,eval}", required=True)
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


def _oracle_batch(env_id: str, seeds: list[int], args, raw: Path) -> tuple[list[dict], str | None]:
    """Run the oracle side process on ``seeds``: (one record per seed, the env error that stopped it)."""
    from . import runner

    stopped: list[str] = []

    def abort(rec):
        if rec["kind"] == "env_error":
            stopped.append(rec["error"])
            return rec["error"]
        return None

    def show(rec):
        if rec["kind"] != "episode":
            return
        if rec.get("success"):
            print(f"{env_id} seed {rec['seed']}: ok, {rec['length']} steps, seconds {rec['seconds']}, "
                  f"render vs state-only replay: max state diff {rec['state_max_diff']:g}", flush=True)
        else:
            print(f"{env_id} seed {rec['seed']}: failed at {rec.get('stage')}: {rec.get('error')}", flush=True)

    recs = runner.supervise(
        seeds, lambda left: [env_id, "--seeds", *map(str, left), "--out", str(raw), "--image-size",
                             str(args.image_size)], module="oracle", idle_timeout=args.idle_timeout,
        item_of=lambda r: r.get("seed") if r["kind"] == "episode" else None, abort=abort,
        fail=lambda s, why: {"kind": "episode", "env_id": env_id, "seed": s, "success": False, "error": why},
        log=raw / f"{env_id}.log", on_record=show)
    return recs, (stopped[0] if stopped else None)


def _seed_of(path: Path) -> int:
    return int(path.stem.split("_")[1])


def _demos(args) -> int:
    from . import catalog
    from .convert import write_dataset

    if args.out.exists() and any(args.out.iterdir()) and not args.overwrite:
        print(f"error: {args.out} exists (pass --overwrite)", file=sys.stderr)
        return 2
    raw = args.raw or args.out.with_name(args.out.name + ".raw")
    paths: dict[str, list[Path]] = {}
    for env_id in args.env_id:
        if not catalog.has_oracle(env_id):
            print(f"error: {env_id} has no motion-planning oracle; these do: {', '.join(catalog.ORACLE_IDS)}",
                  file=sys.stderr)
            return 2
        catalog.check_env_id(env_id)
        budget = args.max_attempts or 2 * args.episodes
        # raw episodes kept from an earlier run (the same seeds give the same episodes) are reused
        have = sorted((p for p in (raw / env_id).glob("seed_*.npz") if _seed_of(p) >= args.seed), key=_seed_of)
        have = have[: args.episodes]
        next_seed = _seed_of(have[-1]) + 1 if have else args.seed
        tried, t0, last_error = 0, time.perf_counter(), None
        while len(have) < args.episodes and tried < budget:
            seeds = list(range(next_seed, next_seed + min(args.episodes - len(have), budget - tried)))
            next_seed, tried = next_seed + len(seeds), tried + len(seeds)
            recs, stopped = _oracle_batch(env_id, seeds, args, raw)
            have += [Path(r["path"]) for r in recs if r.get("success")]
            last_error = stopped or next((r.get("error") for r in reversed(recs) if not r.get("success")), last_error)
            if stopped:
                break
        print(f"{env_id}: {len(have)}/{args.episodes} demonstrations ({tried} new seeds tried, "
              f"{time.perf_counter() - t0:.0f} s)")
        if len(have) < args.episodes:
            print(f"error: {env_id}: only {len(have)} of {args.episodes} demonstrations (last failure: {last_error})",
                  file=sys.stderr)
            return 1
        paths[env_id] = have
    order = [p for group in zip(*paths.values()) for p in group]  # interleaved: env 1 ep 0, env 2 ep 0, ...
    out = write_dataset(order, args.out, overwrite=args.overwrite)
    print(f"wrote {len(order)} episodes to {out} (LeRobot v3; raw episodes in {raw})")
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
        return {"probe": _probe, "demos": _demos, "eval": _eval}[args.mikasa_command](args)
    except SideEnvMissing as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
