"""``contextvla export``: a plain policy directory from a training checkpoint.

    contextvla export runs/lora/final --merge --out exported/lora-merged     # LoRA folded into the weights
    contextvla export runs/pi0/checkpoints/step_00005000 --out exported/pi0 --dtype bfloat16

The output holds only ``config.json``, ``model.safetensors``, ``stats.json`` (and head assets):
no optimizer / RNG state, original parameter names, loadable by ``ContextVLAPolicy.from_pretrained``
and by every command that takes a checkpoint, without ``peft``. An adapter (LoRA) checkpoint
needs ``--merge`` (its base is rebuilt from the reference it records and checked against its
digest, see ``contextvla.adapters``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a policy / checkpoint directory (plain or LoRA adapter)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (a plain policy directory)")
    parser.add_argument("--merge", action="store_true", help="fold LoRA adapters into the base weights (required "
                                                             "for an adapter checkpoint)")
    parser.add_argument("--dtype", choices=["float32", "bfloat16"], default=None,
                        help="cast every weight (default: keep each weight's dtype)")


def export(checkpoint: str | Path, out: str | Path, *, merge: bool = False, dtype: str | None = None) -> Path:
    from .adapters import FROZEN_DTYPES, AdapterError, export_merged, is_adapter_dir
    from .policy import ContextVLAPolicy

    src, dst = Path(checkpoint), Path(out)
    if is_adapter_dir(src):
        if not merge:
            raise AdapterError(f"{src} is a LoRA adapter checkpoint: pass --merge to fold the adapters into the "
                               "base weights (the output then loads without peft)")
        return export_merged(src, dst, dtype)
    if dst.exists() and dst.resolve() == src.resolve():
        raise ValueError("--out must differ from the checkpoint directory")
    policy = ContextVLAPolicy.from_pretrained(src)
    if dtype is not None:
        policy.to(FROZEN_DTYPES[dtype])
    policy.save_pretrained(dst)
    return dst


def run(args: argparse.Namespace) -> int:
    try:
        out = export(args.checkpoint, args.out, merge=args.merge, dtype=args.dtype)
    except (ValueError, OSError) as e:
        print(f"contextvla export: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
