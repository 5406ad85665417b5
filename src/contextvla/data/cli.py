"""``contextvla dataset``: inspect a LeRobot v3.0 dataset and declare its conventions.

    contextvla dataset info data/my_robot
    contextvla dataset verify data/my_robot [--deep] [--json report.json]     # exit 1 when any error
    contextvla dataset annotate data/my_robot --image-orientation upright --gripper +1=close --action-space ee_pos_abs

``annotate`` writes the conventions into ``meta/info.json`` (under ``contextvla.conventions``,
atomically, every other field kept); a value that contradicts one already declared needs ``--force``.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .conventions import GRIPPER_VALUES

    sub = parser.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser("info", help="cameras, dimensions, fps and declared conventions of a dataset")
    info.add_argument("root", help="dataset directory or hub repo id")
    ver = sub.add_parser("verify", help="every problem of a dataset in one pass (exit 1 when any error)",
                         description="Checks metadata, parquet schemas / dtypes / NaN, episode indices, row and "
                                     "episode consistency and the video files (present, open, long enough); "
                                     "--deep also decodes every frame. See contextvla.data.verify.")
    ver.add_argument("root", help="local dataset directory")
    ver.add_argument("--deep", action="store_true", help="also decode every video frame and check file checksums")
    ver.add_argument("--json", metavar="OUT", help="write the whole report as JSON")
    ver.add_argument("--limit", type=int, default=200, help="problems printed (default 200; the JSON has all)")
    ann = sub.add_parser("annotate", help="declare the dataset's conventions in its meta/info.json")
    ann.add_argument("root", help="local dataset directory")
    ann.add_argument("--image-orientation",
                     help="how images are stored: upright (row 0 = top of the scene), rot180, ...")
    ann.add_argument("--gripper", choices=GRIPPER_VALUES, help="what a gripper action of +1 does")
    ann.add_argument("--action-space", help="what actions are, e.g. ee_pos_abs, ee_delta, joint_pos_abs")
    ann.add_argument("--force", action="store_true", help="replace values the dataset already declares")


def run(args: argparse.Namespace) -> int:
    from .format import DatasetFormatError

    if args.dataset_command == "verify":
        return _verify(args)
    try:
        if args.dataset_command == "annotate":
            from .conventions import annotate

            values = {"image_orientation": args.image_orientation, "gripper": args.gripper,
                      "action_space": args.action_space}
            conventions = annotate(args.root, values, force=args.force)
            print(f"{args.root}: conventions {json.dumps(conventions)}")
        else:
            print(json.dumps(dataset_info(args.root), indent=2))
    except (FileNotFoundError, DatasetFormatError, ValueError) as e:
        print(f"contextvla dataset: error: {e}", file=sys.stderr)
        return 2
    return 0


def dataset_info(root: str) -> dict:
    """What a policy trained on ``root`` takes from it (see :mod:`.features`), and its conventions."""
    from .conventions import missing_conventions
    from .reader import DatasetMeta

    meta = DatasetMeta(root)
    dims = {key: list(meta.shape(key)) for key in ("observation.state", "action") if key in meta.features}
    return {"root": str(meta.root), "episodes": meta.num_episodes, "frames": meta.num_frames, "fps": meta.fps,
            "cameras": {cam: list(meta.image_size(cam)) for cam in meta.cameras}, "shapes": dims,
            "conventions": meta.conventions, "undeclared_conventions": missing_conventions(meta.conventions)}


def _verify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .verify import verify_dataset

    report = verify_dataset(args.root, deep=args.deep)
    print(report.format(limit=args.limit))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    return 0 if report.ok else 1
