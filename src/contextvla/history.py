"""The frame history a deployed policy keeps between control steps.

A frame arrives every control step; the policy's window at step t is the frames of steps
t - (T-1) s, ..., t - s, t (T = num_frames, s = frame_stride). Steps before the episode start are
filled with the first frame and flagged as padding, exactly as the dataset does
(``observation.images.<camera>_is_pad``), so deployment sees what training saw.

Items are opaque (raw frames, or per-frame image tokens for the streaming cache).
"""

from __future__ import annotations

from collections import deque
from typing import Any


class FrameHistory:
    def __init__(self, num_frames: int, frame_stride: int):
        if num_frames < 1 or frame_stride < 1:
            raise ValueError(f"num_frames={num_frames} and frame_stride={frame_stride} must be >= 1")
        self.num_frames = num_frames
        self.frame_stride = frame_stride
        self._items: deque[Any] = deque(maxlen=(num_frames - 1) * frame_stride + 1)
        self._first: Any = None
        self.steps = 0  # frames pushed since reset

    def reset(self) -> None:
        self._items.clear()
        self._first = None
        self.steps = 0

    def push(self, item: Any) -> None:
        if self.steps == 0:
            self._first = item
        self._items.append(item)
        self.steps += 1

    def step_indices(self, at_step: int | None = None) -> list[int]:
        """Episode step of each window slot (negative = before the episode start)."""
        t = self.steps - 1 if at_step is None else at_step
        return [t - (self.num_frames - 1 - j) * self.frame_stride for j in range(self.num_frames)]

    def window(self) -> tuple[list[Any], list[bool]]:
        """(items oldest first, is_pad flags) for the current step."""
        if self.steps == 0:
            raise RuntimeError("FrameHistory.window() before any frame was pushed")
        items, pads = [], []
        newest = self.steps - 1
        for s in self.step_indices():
            if s < 0:
                items.append(self._first)
                pads.append(True)
            else:
                items.append(self._items[len(self._items) - 1 - (newest - s)])
                pads.append(False)
        return items, pads
