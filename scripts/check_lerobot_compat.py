"""Open a dataset with LeRobot's own ``LeRobotDataset`` and compare it with ``contextvla.data``.

    python scripts/check_lerobot_compat.py data/pick-place [--frames 4 --stride 2 --horizon 5]

Needs ``lerobot`` importable (it is not a dependency of this project: it pins older torch,
transformers and huggingface-hub). Install it somewhere else and put it on ``PYTHONPATH``, e.g.

    pip install --target /tmp/lerobot-env --no-deps lerobot==0.4.4
    pip install --target /tmp/lerobot-env "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" jsonlines deepdiff
    PYTHONPATH=/tmp/lerobot-env python scripts/check_lerobot_compat.py data/pick-place

Checks, for a few single frames and for multi-frame windows (LeRobot's ``delta_timestamps`` vs our
``frame_stride`` / ``action_horizon``, clamped at episode ends with ``*_is_pad``): episode / frame /
index / timestamp, task string, state, action chunk, pad masks and decoded video frames are
identical. Exits 1 with the first difference.

Without a working torchvision (it does not load beside the CPU torch wheel this project uses),
LeRobot's video module cannot be imported: a minimal ``torchvision`` placeholder is registered
so that it imports, and LeRobot's frame decoder is replaced by a PyAV decoder that returns the
frame whose presentation time is nearest each timestamp LeRobot computes (within its tolerance).
What is then checked is LeRobot's side of the format: metadata, file paths, per-episode video
offsets, timestamps and windows; the pixels come from the same mp4 files through PyAV.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import importlib.util
import sys
import types
from pathlib import Path

import numpy as np
import torch


class _Anything:
    """Stands in for every torchvision class LeRobot references at import time (none is called)."""

    def __init__(self, *args, **kwargs):
        pass

    def __getattr__(self, name):
        return _Anything


def _module(name: str) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None)
    mod.__getattr__ = lambda attr: _Anything  # type: ignore[method-assign]
    sys.modules[name] = mod
    return mod


def register_torchvision_placeholder() -> None:
    root = _module("torchvision")
    root.__version__ = "0.0+placeholder"
    for sub in ("io", "transforms", "transforms.v2", "transforms.v2.functional", "transforms.functional"):
        parent_name, _, leaf = f"torchvision.{sub}".rpartition(".")
        setattr(sys.modules[parent_name], leaf, _module(f"torchvision.{sub}"))


def pyav_decoder(video_path, timestamps, tolerance_s, backend=None):
    """(N, C, H, W) float frames in [0, 1] at ``timestamps`` (nearest presentation time) -- LeRobot's shape."""
    import av

    with av.open(str(video_path)) as container:
        stream = container.streams.video[0]
        decoded = [(float(f.pts * stream.time_base), f.to_ndarray(format="rgb24")) for f in container.decode(stream)]
    times = np.array([t for t, _ in decoded])
    frames = []
    for t in timestamps:
        i = int(np.argmin(np.abs(times - t)))
        if abs(times[i] - t) > tolerance_s:
            raise ValueError(f"{video_path}: no frame within {tolerance_s} s of {t} (nearest {times[i]})")
        frames.append(decoded[i][1])
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255


def load_lerobot():
    if importlib.util.find_spec("lerobot") is None:
        sys.exit("lerobot is not importable: see this script's docstring for a side install")
    try:
        import torchvision  # noqa: F401
        placeholder = False
    except Exception:  # noqa: BLE001 (a broken install fails in many ways)
        sys.modules.pop("torchvision", None)
        register_torchvision_placeholder()
        placeholder = True
    import lerobot
    from lerobot.datasets import lerobot_dataset

    if placeholder:
        lerobot_dataset.decode_video_frames = pyav_decoder
    return lerobot_dataset, getattr(lerobot, "__version__", "?"), placeholder


def _as_unit(x: torch.Tensor) -> torch.Tensor:
    x = x.float()
    return x / 255 if x.dtype != torch.uint8 and x.max() > 1.5 else x


def compare(theirs: dict, ours: dict, keys: list[str], where: str) -> None:
    for key in keys:
        a, b = theirs[key], ours[key]
        if isinstance(a, str) or isinstance(b, str):
            same = a == b
        elif key.startswith("observation.images.") and not key.endswith("_is_pad"):
            a, b = _as_unit(a), _as_unit(b.reshape(a.shape) if b.numel() == a.numel() else b)
            same = a.shape == b.shape and float((a - b).abs().max()) == 0.0
        else:
            a, b = torch.as_tensor(a), torch.as_tensor(b)
            same = a.shape == b.shape and bool(torch.equal(a.to(b.dtype), b))
        if not same:
            sys.exit(f"DIFFERENT at {where}, key {key!r}:\n  lerobot: {a}\n  contextvla: {b}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--stride", type=int, default=2)
    p.add_argument("--horizon", type=int, default=5)
    args = p.parse_args()

    from contextvla.data.windows import MultiFrameDataset

    lerobot_dataset, version, placeholder = load_lerobot()
    root = str(args.dataset)
    theirs = lerobot_dataset.LeRobotDataset("local/check", root=root, video_backend="pyav")
    ours = MultiFrameDataset(root, num_frames=1, frame_stride=1, action_horizon=1)
    cams = list(ours.cameras)
    print(f"lerobot {version}{' (torchvision placeholder, PyAV decoder)' if placeholder else ''} opened {root}: "
          f"{theirs.num_episodes} episodes, {theirs.num_frames} frames, {theirs.fps} fps, cameras {cams}")
    if (theirs.num_episodes, theirs.num_frames, theirs.fps) != (ours.meta.num_episodes, len(ours), ours.fps):
        sys.exit(f"DIFFERENT totals: lerobot {(theirs.num_episodes, theirs.num_frames, theirs.fps)}, "
                 f"contextvla {(ours.meta.num_episodes, len(ours), ours.fps)}")
    n = len(ours)
    bounds = [ours.base.episode_bounds(e) for e in range(ours.meta.num_episodes)]
    rows = sorted({0, 1, n - 1, *(s for s, _ in bounds), *(max(s, e - 1) for s, e in bounds)})
    images = [f"observation.images.{c}" for c in cams]
    single = ["episode_index", "frame_index", "index", "timestamp", "task", "observation.state", *images]
    for i in rows:
        a, b = theirs[i], ours[i]
        b = {**b, "action": b["action"][0], **{k: b[k][0] for k in images}}
        compare(a, b, [*single, "action"], f"frame {i}")
    print(f"single frames identical at rows {rows}")

    fps = theirs.fps
    deltas = {k: [(j - args.frames + 1) * args.stride / fps for j in range(args.frames)] for k in images}
    deltas["action"] = [j / fps for j in range(args.horizon)]
    theirs_w = lerobot_dataset.LeRobotDataset("local/check", root=root, video_backend="pyav", delta_timestamps=deltas)
    ours_w = MultiFrameDataset(root, num_frames=args.frames, frame_stride=args.stride, action_horizon=args.horizon)
    windows = sorted({*rows, *(min(s + args.stride, e - 1) for s, e in bounds)})
    keys = ["action", "action_is_pad", *images, *(k + "_is_pad" for k in images)]
    for i in windows:
        compare(theirs_w[i], ours_w[i], keys, f"window ending at row {i}")
    print(f"windows ({args.frames} frames, stride {args.stride}, {args.horizon} actions) identical at rows {windows}, "
          "pad masks included")
    return 0


if __name__ == "__main__":
    sys.exit(main())
