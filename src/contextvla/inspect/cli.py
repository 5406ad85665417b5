"""``contextvla inspect``: what a contextvla checkpoint's context token m carries.

    contextvla inspect --policy runs/ctx/final --task pnp-twice --episodes 20 --out outputs/inspect/ctx
    contextvla inspect --policy runs/ctx/final --task clench --eval-episodes 50 --workers 2

Writes ``DIR/inspect.json`` (schema: :mod:`contextvla.inspect.run`) and ``DIR/inspect.png``, and
prints a summary. Exit codes: 0 done, 2 bad input (a checkpoint whose mode has no context token,
an unknown task, a missing checkpoint), 3 a checkpoint that does not fit the task (conventions,
dimensions).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, metavar="CKPT_DIR", help="a checkpoint directory (mode contextvla)")
    p.add_argument("--task", required=True, help="built-in task: pnp-twice, clench, cover-stack, pick-place, cue-place")
    p.add_argument("--episodes", type=int, default=20,
                   help="held-out expert episodes to watch (default 20; the probe trains on the first half)")
    p.add_argument("--seed", type=int, default=20000, help="episode i uses env seed SEED + i (default 20000)")
    p.add_argument("--every", type=int, default=5, help="trace the policy's window every N control steps (default 5)")
    p.add_argument("--max-steps", type=int, default=None, help="limit every episode to N steps (default: the task's)")
    p.add_argument("--eval-episodes", type=int, default=0,
                   help="also evaluate the checkpoint as-is and with mode=drop (m unattendable) on N episodes "
                        "(default 0 = skip; expensive)")
    p.add_argument("--eval-seed", type=int, default=10000, help="evaluation episode i uses seed EVAL_SEED + i")
    p.add_argument("--out", type=Path, default=None, help="output directory (default outputs/inspect/<checkpoint>)")
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel processes (default 1)")
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    p.add_argument("--probe-l2", type=float, default=1e-2,
                   help="L2 strength of the logistic probe on standardized features (default 0.01)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from contextvla.eval.checks import IncompatiblePolicyError

    from .report import plot, summary_text
    from .run import inspect_checkpoint

    ckpt = Path(args.policy)
    out = args.out or Path("outputs") / "inspect" / re.sub(r"[^A-Za-z0-9._-]+", "_", ckpt.resolve().name)
    try:
        report = inspect_checkpoint(ckpt, args.task, episodes=args.episodes, seed=args.seed, every=args.every,
                                    max_steps=args.max_steps, eval_episodes=args.eval_episodes,
                                    eval_seed=args.eval_seed, out_dir=out, workers=args.workers, device=args.device,
                                    l2=args.probe_l2, progress=not args.no_progress,
                                    log=lambda m: print(m, file=sys.stderr))
    except IncompatiblePolicyError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    (out / "inspect.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(report, out / "inspect.png")
    print(summary_text(report))
    print(f"wrote {out / 'inspect.json'}, {out / 'inspect.png'}"
          + (f" and the evaluations in {out / 'drop_eval'}" if report["drop_eval"] else ""))
    return 0
