"""Raw MIKASA oracle episodes (``oracle.py``'s .npz files) -> one LeRobot v3 dataset, with our writer.

    from contextvla.mikasa.convert import write_dataset
    write_dataset(["raw/SeqOfColors3-VLA-v0/seed_0.npz", ...], "data/mikasa-seq3")

Features: ``observation.images.front`` (``base_camera``) and ``.wrist`` (``hand_camera``) as
video, ``observation.state`` (7: TCP xyz, roll / pitch / yaw, gripper opening), ``action`` (7,
``pd_ee_delta_pose`` in [-1, 1]), ``task`` = the env's instruction. Frame t is the observation that
action t was taken from; an episode ends at the step whose action made the env succeed (as the
benchmark's collector cuts them). ``meta/info.json`` declares the conventions
(``catalog.conventions``: upright images, ``+1=open``, ``ee_delta_pose``, 20 fps) and records under
``contextvla.mikasa`` each episode's env id and seed, the render size and the largest physical-state
difference between the rendered and the state-only replays.

Videos are h264 in ``yuv444p`` by default (``PIX_FMT``), not the writer's ``yuv420p``: the MIKASA colour tasks
hinge on cubes 2-3 pixels wide at 64 px, and 4:2:0 keeps one colour sample per 2x2 pixels, so it decodes
SeqOfColors3's cyan cue cube (3, 203, 203) as (128, 150, 129) and the blue one (3, 3, 203) as (57, 9, 55);
4:4:4 gives (18, 200, 180) and (12, 8, 198) at ~8% more bytes (docs/mikasa.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import catalog

PIX_FMT = "yuv444p"


def load_episode(path: str | Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        ep = {k: z[k] for k in z.files}
    for key in ("front", "wrist", "state", "action"):
        if key not in ep:
            raise ValueError(f"{path}: not a MIKASA oracle episode (no {key!r})")
    n = len(ep["action"])
    if not (len(ep["front"]) == len(ep["wrist"]) == len(ep["state"]) == n) or n == 0:
        raise ValueError(f"{path}: lengths differ (front {len(ep['front'])}, wrist {len(ep['wrist'])}, "
                         f"state {len(ep['state'])}, action {n})")
    return ep


def features(image_size: int) -> dict:
    feats = {f"observation.images.{c}": {"dtype": "video", "shape": [image_size, image_size, 3],
                                          "names": ["height", "width", "channels"]} for c in catalog.CAMERAS}
    feats["observation.state"] = {"dtype": "float32", "shape": [catalog.STATE_DIM], "names": list(catalog.STATE_NAMES)}
    feats["action"] = {"dtype": "float32", "shape": [catalog.ACTION_DIM], "names": list(catalog.ACTION_NAMES)}
    return feats


def write_dataset(paths: Sequence[str | Path], out: str | Path, *, overwrite: bool = False,
                  pix_fmt: str = PIX_FMT) -> Path:
    """Write the episodes in ``paths`` (in that order) to a LeRobot v3 dataset at ``out``."""
    from ..data import LeRobotWriter

    if not paths:
        raise ValueError("no oracle episodes to convert")
    first = load_episode(paths[0])
    size = int(first["front"].shape[1])
    summary: dict = {"image_size": size, "benchmark_image_size": catalog.BENCHMARK_IMAGE_SIZE,
                     "control_mode": catalog.CONTROL_MODE, "cameras": dict(catalog.CAMERAS),
                     "episodes": [], "source": "mikasa-robo-suite motion-planning oracles (contextvla.mikasa.oracle)"}
    with LeRobotWriter(out, fps=catalog.CONTROL_HZ, features=features(size), robot_type="mikasa_panda_wristcam",
                       conventions=catalog.conventions(), overwrite=overwrite, video_pix_fmt=pix_fmt) as writer:
        for path in paths:
            ep = first if path is paths[0] else load_episode(path)
            if ep["front"].shape[1:] != (size, size, 3):
                raise ValueError(f"{path}: images {ep['front'].shape[1:]}, the dataset's are ({size}, {size}, 3)")
            writer.add_episode({"observation.images.front": ep["front"], "observation.images.wrist": ep["wrist"],
                                "observation.state": ep["state"].astype(np.float32),
                                "action": ep["action"].astype(np.float32)}, task=str(ep["task"]))
            summary["episodes"].append({"env_id": str(ep["env_id"]), "seed": int(ep["seed"]),
                                        "length": len(ep["action"]),
                                        "state_max_diff": float(ep.get("state_max_diff", np.nan))})
        env_ids = sorted({e["env_id"] for e in summary["episodes"]})
        summary["env_ids"] = env_ids
        summary["episodes_per_env"] = {i: sum(e["env_id"] == i for e in summary["episodes"]) for i in env_ids}
        writer.extra_metadata["mikasa"] = summary
    return Path(out)
