"""``contextvla train``: train a policy from a YAML/JSON config with dotted overrides.

    contextvla train --config configs/cpu_small_pnp.yaml
    contextvla train --config cfg.yaml steps=500 optimizer.lr=1e-4 policy.num_frames=4
    contextvla train --config cfg.yaml --resume            # continue from the run's latest checkpoint
    contextvla train --resume runs/pnp                     # same, with the config saved in the run
    torchrun --nproc_per_node 4 -m contextvla train --config cfg.yaml     # or: accelerate launch -m contextvla ...

The resolved config is written to ``<run>/train_config.yaml``. Exit status: 0 done, 2 bad
config / dataset (nothing trained; a dataset that fails the start-up check prints its report),
3 NaN/inf loss or gradient ``max_nonfinite_steps`` steps in a row (stopped; the offending batches
are in ``<run>/nonfinite_batches.json``), 4 a batch could not be loaded (the error names its
samples), 5 a checkpoint could not be written (full disk; the previous one is intact). Earlier
checkpoints are intact in every case (docs/reliability.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", "-c", type=Path, help="YAML or JSON train config")
    parser.add_argument("--preset", help="train preset to start from (pi0, pi0-fast, groot, cpu-small, tiny, ...); "
                                         "default: the config's `preset`")
    parser.add_argument("--resume", nargs="?", const=True, default=False, metavar="PATH",
                        help="continue a run: its latest checkpoint, or the checkpoint / run directory PATH")
    parser.add_argument("--output-dir", help="run directory (same as output_dir=...)")
    parser.add_argument("--until-step", type=int, help="stop (with a checkpoint) after this step")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="dotted overrides, e.g. optimizer.lr=1e-4 dataset.path=data/pnp policy.num_frames=4")


def _config(args: argparse.Namespace):
    from .checkpoint import CONFIG_NAME
    from .config import load_config

    overrides = list(args.overrides)
    if args.output_dir:
        overrides.append(f"output_dir={args.output_dir}")
    path = args.config
    if path is None and isinstance(args.resume, str):  # a run or checkpoint directory carries its config
        path = Path(args.resume) / CONFIG_NAME
        if not path.is_file():
            raise FileNotFoundError(f"--resume {args.resume}: no {CONFIG_NAME} there; pass --config")
    if path is None and args.preset is None:
        raise ValueError("give --config FILE (or --preset NAME, or --resume RUN_DIR)")
    return load_config(path, overrides, preset=args.preset)


def run(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .errors import CheckpointWriteError, DataLoadError, NonFiniteLossError, TrainError

    if isinstance(args.resume, str) and "=" in args.resume and not Path(args.resume).exists():
        # `--resume steps=30`: argparse took the first override for --resume's optional PATH
        args.overrides.insert(0, args.resume)
        args.resume = True
    try:
        cfg = _config(args)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"contextvla train: error: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        import yaml

        print(yaml.safe_dump(cfg.to_dict(), sort_keys=False), end="")
        return 0
    from .loop import Trainer

    try:
        result = Trainer(cfg, resume=args.resume).train(until_step=args.until_step)
        leave_process_group()
    except (NonFiniteLossError, DataLoadError, CheckpointWriteError) as e:
        print(f"contextvla train: error: {e}", file=sys.stderr)
        return 3 if isinstance(e, NonFiniteLossError) else 4 if isinstance(e, DataLoadError) else 5
    except TrainError as e:
        print(f"contextvla train: error: {e}", file=sys.stderr)
        if os.environ.get("CONTEXTVLA_DEBUG"):
            raise
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(result.to_dict(), indent=2))
    return 0


def leave_process_group() -> None:
    """Leave torch.distributed once every rank is done: a process exiting with gloo's threads still alive
    aborts after a successful run ("terminate called without an active exception", exit -6), 1 run in 3 here."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()

