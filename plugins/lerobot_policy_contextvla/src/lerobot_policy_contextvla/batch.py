"""LeRobot batches -> contextvla batches (docs/CONTRACTS.md of the contextvla repository).

LeRobot's dataset, built with the config's ``observation_delta_indices``, returns every
``observation.*`` key as a window: images (B, T, C, H, W) with ``<key>_is_pad`` (B, T), which is
what contextvla takes, and the state as (B, T, S), of which contextvla reads the current one (the
last). A one-frame policy (``mode=single``) gets no window from LeRobot (delta indices None):
its (B, C, H, W) images become (B, 1, C, H, W). Everything else passes through unchanged, so the
inner model raises its own errors (missing camera, wrong shapes, NaNs, long prompts);
:func:`explain` adds what a LeRobot user should change.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch

from .configuration_contextvla import IMAGE_PREFIX, STATE_KEY


def to_core_batch(batch: Mapping[str, Any], cameras: list[str], frames: int) -> dict[str, Any]:
    """A shallow copy of ``batch`` shaped for the inner model (``frames``: frames per window)."""
    out = dict(batch)
    if frames == 1:
        for cam in cameras:
            key = IMAGE_PREFIX + cam
            img = out.get(key)
            if isinstance(img, torch.Tensor) and img.ndim == 4:
                out[key] = img[:, None]
                pad = out.get(key + "_is_pad")
                if isinstance(pad, torch.Tensor) and pad.ndim == 1:
                    out[key + "_is_pad"] = pad[:, None]
    state = out.get(STATE_KEY)
    if isinstance(state, torch.Tensor) and state.ndim == 3:  # a wrong window length is the images' error
        out[STATE_KEY] = state[:, -1]
    return out


def single_frames(batch: Mapping[str, Any], cameras: list[str]) -> bool:
    """True when every camera present carries one frame per sample (B, C, H, W): a control step."""
    dims = [batch[IMAGE_PREFIX + c].ndim for c in cameras if isinstance(batch.get(IMAGE_PREFIX + c), torch.Tensor)]
    return bool(dims) and all(d == 4 for d in dims)


def explain(error: ValueError, batch: Mapping[str, Any], cameras: list[str], frames: int,
            delta_indices: list[int] | None, training: bool = True) -> ValueError:
    """The inner model's error, with a hint for LeRobot users where the cause is LeRobot-side."""
    msg = str(error)
    hints = []
    for cam in cameras:
        img = batch.get(IMAGE_PREFIX + cam)
        if isinstance(img, torch.Tensor) and img.ndim == 5 and img.shape[1] != frames:
            hints.append(f"{IMAGE_PREFIX + cam} holds {img.shape[1]} frames, the policy reads {frames}: build the "
                         f"dataset with the policy's observation_delta_indices {delta_indices} (lerobot-train does; "
                         "a LeRobotDataset made by hand needs delta_timestamps for every observation key)")
            break
        if isinstance(img, torch.Tensor) and img.ndim == 4 and frames > 1 and training:
            hints.append(f"{IMAGE_PREFIX + cam} is one frame per sample {tuple(img.shape)}: training needs the "
                         f"history window, i.e. a dataset built with delta_timestamps from the policy's "
                         f"observation_delta_indices {delta_indices} (one frame per call is for select_action)")
            break
    missing = [c for c in cameras if IMAGE_PREFIX + c not in batch]
    if missing:
        hints.append(f"camera(s) {missing} are policy input features; map a camera of another name with "
                     "--rename_map='{\"observation.images.<yours>\": \"observation.images.<policy's>\"}'")
    if not hints:
        return error
    return ValueError(msg + " [LeRobot: " + "; ".join(hints) + "]")
