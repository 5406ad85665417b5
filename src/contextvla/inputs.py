"""The policy's inputs: the checks every entry point runs on frames, tasks and the state.

``ContextVLAPolicy.prepare_observation`` (a batch of frame windows), ``inference.StreamingPolicy``
(one frame per control step) and ``serve.mapping`` (a client's message) take their inputs through
these functions, so a bad input fails with the same clear message (the key, what was expected,
what came) wherever it enters. The key names are ``contextvla.io_keys``. ``error`` is the
exception class to raise (``ValueError`` by default; the server passes its ``ObservationError``).

Nothing here normalizes or tokenizes: that is the policy's (``policy.prepare_state``,
``policy.prompt_tokens``), with its statistics and tokenizer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from .image_resize import resize_with_pad
from .io_keys import IMAGE_PREFIX, PAD_SUFFIX, TASK_KEY, image_key, pad_key

Error = type[Exception]


def tasks_of(obs: Mapping[str, Any], where: str = "batch", batch: int | None = None,
             error: Error = ValueError) -> list[str]:
    """The instructions of ``obs`` (a list of str, one per sample; ``batch``: the expected count)."""
    if TASK_KEY not in obs:
        raise error(f"{where} has no 'task' (list[str], one instruction per sample)")
    tasks = obs[TASK_KEY]
    if isinstance(tasks, str):
        raise error(f"{where}['task'] must be a list of strings, got a single str")
    if batch is not None and len(tasks) != batch:
        raise error(f"{where}['task'] has {len(tasks)} entries for a batch of {batch} frames")
    return list(tasks)


def unit_images(key: str, img: torch.Tensor, error: Error = ValueError,
                hint: str = "divide uint8 images by 255") -> torch.Tensor:
    """uint8 -> float / 255; float images must lie in [0, 1]; anything else is refused."""
    if img.dtype == torch.uint8:
        return img.float() / 255.0
    if not img.is_floating_point():
        raise error(f"{key}: expected float in [0, 1] or uint8, got {img.dtype}")
    lo, hi = float(img.detach().min()), float(img.detach().max())
    if not (lo >= 0.0 and hi <= 1.0):
        raise error(f"{key}: values must lie in [0, 1] (got min {lo:.3g}, max {hi:.3g}); {hint}")
    return img


def fit_image_size(key: str, img: torch.Tensor, image_size: Sequence[int], resize: str) -> torch.Tensor:
    """Float images (..., 3, H, W) in [0, 1] at ``image_size``: unchanged if they are, fitted with
    ``resize_with_pad`` under ``resize="pad"``, else a ``ValueError`` naming ``key``."""
    h, w = image_size
    if tuple(img.shape[-2:]) == (h, w):
        return img
    if resize != "pad":
        raise ValueError(f"{key}: images are {tuple(img.shape[-2:])}, the policy takes {(h, w)} "
                         "(image_resize='pad' fits other sizes)")
    lead = img.shape[:-3]
    return resize_with_pad(img.reshape(-1, *img.shape[-3:]), h, w).reshape(*lead, img.shape[-3], h, w)


def missing_camera(key: str, cameras: Sequence[str], have: Mapping[str, Any], where: str = "batch") -> ValueError:
    """The error for a camera the policy reads and ``have`` lacks."""
    present = sorted(k for k in have if k.startswith(IMAGE_PREFIX) and not k.endswith(PAD_SUFFIX))
    return ValueError(f"{where} is missing {key!r} (policy cameras {list(cameras)}; {where} has {present})")


def check_pad_flags(pads: Mapping[str, torch.Tensor], error: Error = ValueError) -> torch.Tensor:
    """The frame-padding flags of every camera (key -> bool (..., T)), which must agree, and never flag
    the current (last) frame; returns the first camera's."""
    (first_key, first), *rest = pads.items()
    for key, pad in rest:
        if not torch.equal(pad, first):
            raise error(f"{key} differs from {first_key}: all cameras of a frame must be padded together")
    if bool(first[..., -1].any()):
        raise error(f"{first_key}: the current (last) frame is marked as padding")
    return first


def window_images(batch: Mapping[str, Any], cfg: Any, frames: int, b: int,
                  device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch's frame windows: images (B, T, V, 3, H, W) float on ``device`` and frame padding (B, T)
    bool (on the CPU), T = ``frames``. ``cfg``: the policy config (cameras, image_size, image_resize)."""
    h, w = cfg.image_size
    views, pads = [], {}
    for cam in cfg.cameras:
        key = image_key(cam)
        if key not in batch:
            raise missing_camera(key, cfg.cameras, batch)
        img = torch.as_tensor(batch[key])
        expect = (b, frames, 3, h, w)
        resizable = cfg.image_resize == "pad" and img.ndim == 5 and tuple(img.shape[:3]) == expect[:3]
        if tuple(img.shape) != expect and not resizable:
            raise ValueError(f"{key}: expected shape (B, T, C, H, W) = {expect}, got {tuple(img.shape)}"
                             + ("" if cfg.image_resize == "pad" else " (image_resize='pad' fits other sizes)"))
        img = unit_images(key, img)
        views.append(fit_image_size(key, img.to(device, torch.float32), cfg.image_size, cfg.image_resize))
        pad = batch.get(pad_key(key))
        pad = torch.zeros(b, frames, dtype=torch.bool) if pad is None else torch.as_tensor(pad).bool()
        if tuple(pad.shape) != (b, frames):
            raise ValueError(f"{pad_key(key)}: expected shape (B, T) = {(b, frames)}, got {tuple(pad.shape)}")
        pads[pad_key(key)] = pad.cpu()
    return torch.stack(views, dim=2), check_pad_flags(pads)


def frame_images(obs: Mapping[str, Any], cfg: Any, device: torch.device) -> torch.Tensor:
    """One control step's frames: ``observation.images.<camera>`` (B, 3, H, W) each -> (B, V, 3, H, W)
    float on ``device`` (fitted to ``image_size`` under ``image_resize="pad"``)."""
    h, w = cfg.image_size
    views, b = [], None
    for cam in cfg.cameras:
        key = image_key(cam)
        if key not in obs:
            raise ValueError(f"observation is missing {key!r} (policy cameras {list(cfg.cameras)})")
        img = torch.as_tensor(obs[key])
        resizes = cfg.image_resize == "pad"  # a pi0 checkpoint fits other sizes, as the policy does
        if img.ndim != 4 or img.shape[1] != 3 or (not resizes and tuple(img.shape[2:]) != (h, w)):
            raise ValueError(f"{key}: expected one frame per sample (B, C, H, W) = (B, 3, {h}, {w}), "
                             f"got {tuple(img.shape)}")
        if b is None:
            b = img.shape[0]
        elif img.shape[0] != b:
            raise ValueError(f"{key}: batch size {img.shape[0]} differs from the other cameras' ({b})")
        img = unit_images(key, img)
        views.append(fit_image_size(key, img.to(device, torch.float32), cfg.image_size, cfg.image_resize))
    return torch.stack(views, dim=1)


def vector(obs: Mapping[str, Any], key: str, b: int, dim: int, device: torch.device) -> torch.Tensor:
    """A raw (un-normalized) vector feature (B, dim) as float32 on ``device``: present, shaped, finite."""
    if key not in obs:
        raise ValueError(f"batch is missing {key!r}")
    x = torch.as_tensor(obs[key])
    if tuple(x.shape) != (b, dim):
        raise ValueError(f"{key}: expected shape (B, {key.split('.')[-1]}_dim) = {(b, dim)}, got {tuple(x.shape)}")
    x = x.to(device, torch.float32)
    if not torch.isfinite(x).all():
        raise ValueError(f"{key} contains NaN or inf")
    return x
