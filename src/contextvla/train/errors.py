"""The errors training stops with (each message says why, and what to change)."""

from __future__ import annotations


class TrainError(RuntimeError):
    """Training cannot start or cannot go on; the message says why (and what to change)."""


class NonFiniteLossError(TrainError):
    """The loss (or the gradient, or the weights) became NaN/inf at ``step``; nothing of that step was saved."""

    def __init__(self, step: int, message: str):
        super().__init__(message)
        self.step = step


class DataLoadError(TrainError):
    """Loading a batch failed during training (``step``); the message names the samples, episodes, frames, files."""

    def __init__(self, step: int, message: str):
        super().__init__(message)
        self.step = step


class CheckpointWriteError(TrainError):
    """A checkpoint (or ``final/``) could not be written (full disk, ...); the previous one is intact."""

    def __init__(self, step: int, path: str, message: str):
        super().__init__(message)
        self.step, self.path = step, path
