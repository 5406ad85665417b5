"""Data-loader throughput: samples/s of multi-frame, multi-camera windows through a torch DataLoader.

``contextvla bench`` calls :func:`loader_throughput` and compares the number with train steps/s.
"""

from __future__ import annotations

import platform
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from .video import COUNTERS, reset_counters
from .windows import MultiFrameDataset
from .writer import LeRobotWriter


def write_synthetic_dataset(root: str | Path, *, episodes: int = 4, length: int = 100,
                            cameras: Sequence[str] = ("front", "wrist"), image_size: tuple[int, int] = (64, 64),
                            state_dim: int = 4, action_dim: int = 4, fps: int = 20, seed: int = 0) -> Path:
    """A small dataset of smoothly moving gradients (compresses like camera footage, not like noise)."""
    rng = np.random.default_rng(seed)
    h, w = image_size
    features = {f"observation.images.{c}": {"dtype": "video", "shape": [h, w, 3]} for c in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim]}
    features["action"] = {"dtype": "float32", "shape": [action_dim]}
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    with LeRobotWriter(root, fps=fps, features=features, robot_type="synthetic", overwrite=True) as writer:
        for e in range(episodes):
            t = np.arange(length, dtype=np.float32)[:, None, None]
            ep: dict[str, Any] = {}
            for ci, c in enumerate(cameras):
                base = 128 + 100 * np.sin((xx[None] + 2 * t + 17 * ci + 5 * e) / 9.0) * np.cos(yy[None] / 11.0)
                img = np.stack([base, np.roll(base, 7, axis=2), 255 - base], axis=-1)
                ep[f"observation.images.{c}"] = np.clip(img, 0, 255).astype(np.uint8)
            ep["observation.state"] = np.cumsum(rng.normal(size=(length, state_dim)), 0).astype(np.float32)
            ep["action"] = rng.normal(size=(length, action_dim)).astype(np.float32)
            writer.add_episode(ep, task=f"synthetic task {e % 2}")
    return Path(root)


def loader_throughput(root: str | Path | None = None, *, num_workers: int = 2, batch_size: int = 8,
                      num_batches: int = 20, warmup_batches: int = 2, num_frames: int = 8, frame_stride: int = 1,
                      action_horizon: int = 10, cameras: Sequence[str] | None = None,
                      image_size: tuple[int, int] = (64, 64), synthetic_episodes: int = 4,
                      synthetic_length: int = 100, seed: int = 0) -> dict[str, Any]:
    """Samples/s of ``num_frames``-frame windows (default 8 frames, 2 cameras) through a DataLoader.

    ``root=None`` writes a synthetic 2-camera dataset (``image_size``) to a temporary directory.
    Samples are drawn shuffled, as in training. Returns a JSON-able dict.
    """
    tmp = None
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="contextvla-bench-")
        root = write_synthetic_dataset(Path(tmp.name) / "ds", episodes=synthetic_episodes, length=synthetic_length,
                                       cameras=tuple(cameras or ("front", "wrist")), image_size=image_size, seed=seed)
        cameras = None
    try:
        ds = MultiFrameDataset(root, num_frames=num_frames, frame_stride=frame_stride,
                               action_horizon=action_horizon, cameras=cameras)
        gen = torch.Generator().manual_seed(seed)
        loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=num_workers, drop_last=True,
                            generator=gen, persistent_workers=num_workers > 0)
        reset_counters()

        def batches():
            while True:
                yield from loader

        it = batches()
        t0 = time.perf_counter()
        for _ in range(warmup_batches):
            next(it)
        t1 = time.perf_counter()
        for _ in range(num_batches):
            batch = next(it)
        t2 = time.perf_counter()
        seconds = t2 - t1
        key = f"observation.images.{ds.cameras[0]}"
        result = {
            "samples_per_s": num_batches * batch_size / seconds,
            "batches_per_s": num_batches / seconds,
            "seconds": seconds,
            "startup_seconds": t1 - t0,
            "num_workers": num_workers,
            "batch_size": batch_size,
            "num_batches": num_batches,
            "num_frames": num_frames,
            "frame_stride": frame_stride,
            "action_horizon": action_horizon,
            "cameras": list(ds.cameras),
            "image_shape": list(batch[key].shape[-3:]),
            "dataset": str(root) if tmp is None else "synthetic",
            "dataset_frames": len(ds),
            "torch_threads": torch.get_num_threads(),
            "machine": platform.machine(),
        }
        if num_workers == 0:  # decoder counters live in the worker processes otherwise
            n = (warmup_batches + num_batches) * batch_size * len(ds.cameras)
            result["seeks_per_window"] = COUNTERS["seeks"] / n
            result["decoded_frames_per_window"] = COUNTERS["decoded_frames"] / n
        return result
    finally:
        if tmp is not None:
            tmp.cleanup()
