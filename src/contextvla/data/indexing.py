"""Window indexing: the offsets of a frame window / action chunk around a row and their clamping into
the row's episode (``<key>_is_pad`` where an index fell outside), as LeRobot's ``delta_timestamps``.
Pure numpy, used by the reader (``LeRobotDataset.window``) and the multi-frame windows."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def frame_deltas(num_frames: int, frame_stride: int = 1) -> list[int]:
    """Offsets of a history window ending at the current frame: [-(T-1)s, ..., -s, 0]."""
    if num_frames < 1 or frame_stride < 1:
        raise ValueError(f"num_frames ({num_frames}) and frame_stride ({frame_stride}) must be >= 1")
    return [-(num_frames - 1 - i) * frame_stride for i in range(num_frames)]


def chunk_deltas(action_horizon: int) -> list[int]:
    """Offsets of an action chunk starting at the current frame: [0, 1, ..., H-1]."""
    if action_horizon < 1:
        raise ValueError(f"action_horizon must be >= 1, got {action_horizon}")
    return list(range(action_horizon))


def clamp_window(row: int, deltas: Sequence[int], start: int, end: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows clamped to [start, end-1], is_pad) for ``row + deltas``; ``end`` is exclusive."""
    if not start <= row < end:
        raise ValueError(f"row {row} is outside its episode [{start}, {end})")
    q = row + np.asarray(deltas, dtype=np.int64)
    pad = (q < start) | (q >= end)
    return np.clip(q, start, end - 1), pad
