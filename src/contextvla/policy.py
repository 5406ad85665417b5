"""ContextVLAPolicy: config + backbone + context compression + action head, with LeRobot's API.

Batch keys (see docs/CONTRACTS.md): ``observation.images.<camera>`` float (B, T, C, H, W) in
[0, 1] (uint8 is accepted and divided by 255) at ``image_size`` (another size is fitted with
``resize_with_pad`` when ``image_resize="pad"``, as ``load_pi0`` sets it), optional
``observation.images.<camera>_is_pad`` (B, T) bool, ``observation.state`` (B, S), ``action``
(B, H, D), optional ``action_is_pad`` (B, H), ``task`` list[str]. Values are raw: the policy
normalizes on the way in and un-normalizes on the way out, with the statistics it was given
(saved next to its weights).
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import load_model, save_model
from torch import nn

from . import context
from .backbones import build_backbone
from .config import ContextVLAConfig
from .heads import build_head, checkpoint_overrides
from .heads.rtc import RTCInputs, make_guide
from .history import FrameHistory
from .image_resize import resize_with_pad
from .normalize import Normalizer, Stats
from .text import make_tokenizer, tokenize_prompts

IMAGE_KEY = "observation.images.{}"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
CONFIG_NAME, WEIGHTS_NAME, STATS_NAME = "config.json", "model.safetensors", "stats.json"


class ContextVLAPolicy(nn.Module):
    name = "contextvla"

    def __init__(self, config: ContextVLAConfig, stats: Stats | None = None, *, load_backbone_weights: bool = True):
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config, load_pretrained=load_backbone_weights)
        self.head = build_head(config)
        self.head.attach(self.backbone)  # e.g. the DiT head truncates and freezes the backbone
        self.normalizer = Normalizer(config.normalization, stats,
                                     dims={STATE_KEY: config.state_dim, ACTION_KEY: config.action_dim},
                                     style=config.normalization_style)
        self.tokenizer = make_tokenizer(config.tokenizer)
        if self.tokenizer.vocab_size > config.backbone.vocab_size:
            raise ValueError(f"tokenizer {config.tokenizer!r} has {self.tokenizer.vocab_size} ids, more than the "
                             f"backbone vocabulary ({config.backbone.vocab_size})")
        self.gradient_checkpointing = False
        self._history = FrameHistory(config.input_frames, config.frame_stride)
        self._queue: deque[torch.Tensor] = deque()
        self._last_action: torch.Tensor | None = None  # what a "hold" decode fallback repeats

    # ------------------------------------------------------------------------------------------
    # input handling
    # ------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def set_stats(self, stats: Stats) -> None:
        self.normalizer.set_stats(stats, dims={STATE_KEY: self.config.state_dim, ACTION_KEY: self.config.action_dim})
        self.normalizer.to(self.device)

    def prepare_observation(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Validate and convert a batch: images (B, T, V, 3, H, W), frame_pad (B, T), state (B, max_S), text."""
        cfg = self.config
        # ``single`` reads only the current frame: it takes a 1-frame batch, or a num_frames batch
        # whose past frames it ignores (so one dataset can feed every mode).
        t_expected = cfg.num_frames
        first = next((torch.as_tensor(batch[IMAGE_KEY.format(c)]) for c in cfg.cameras if IMAGE_KEY.format(c) in batch), None)
        if cfg.mode == "single" and first is not None and first.ndim == 5 and first.shape[1] == 1:
            t_expected = 1
        h, w = cfg.image_size
        device = self.device
        if "task" not in batch:
            raise ValueError("batch has no 'task' (list[str], one instruction per sample)")
        tasks = batch["task"]
        if isinstance(tasks, str):
            raise ValueError("batch['task'] must be a list of strings, got a single str")
        b = len(tasks)
        views, pads = [], None
        for cam in cfg.cameras:
            key = IMAGE_KEY.format(cam)
            if key not in batch:
                have = sorted(k for k in batch if k.startswith("observation.images.") and not k.endswith("_is_pad"))
                raise ValueError(f"batch is missing {key!r} (policy cameras {list(cfg.cameras)}; batch has {have})")
            img = torch.as_tensor(batch[key])
            expect = (b, t_expected, 3, h, w)
            resizable = cfg.image_resize == "pad" and img.ndim == 5 and tuple(img.shape[:3]) == expect[:3]
            if tuple(img.shape) != expect and not resizable:
                raise ValueError(f"{key}: expected shape (B, T, C, H, W) = {expect}, got {tuple(img.shape)}"
                                 + ("" if cfg.image_resize == "pad" else " (image_resize='pad' fits other sizes)"))
            if img.dtype == torch.uint8:
                img = img.float() / 255.0
            elif not img.is_floating_point():
                raise ValueError(f"{key}: expected float in [0, 1] or uint8, got {img.dtype}")
            lo, hi = float(img.detach().min()), float(img.detach().max())
            if not (lo >= 0.0 and hi <= 1.0):
                raise ValueError(f"{key}: values must lie in [0, 1] (got min {lo:.3g}, max {hi:.3g}); "
                                 "divide uint8 images by 255")
            views.append(self.fit_image_size(key, img.to(device, torch.float32)))
            pad = batch.get(key + "_is_pad")
            pad = torch.zeros(b, t_expected, dtype=torch.bool) if pad is None else torch.as_tensor(pad).bool()
            if tuple(pad.shape) != (b, t_expected):
                raise ValueError(f"{key}_is_pad: expected shape (B, T) = {(b, t_expected)}, got {tuple(pad.shape)}")
            if pads is not None and not torch.equal(pads, pad.cpu()):
                raise ValueError(f"{key}_is_pad differs from {IMAGE_KEY.format(cfg.cameras[0])}_is_pad: all cameras "
                                 "of a frame must be padded together")
            pads = pad.cpu()
        if bool(pads[:, -1].any()):
            raise ValueError("the current (last) frame is marked as padding in *_is_pad")
        state = self._vector(batch, STATE_KEY, b, cfg.state_dim, cfg.max_state_dim)
        ids, valid = tokenize_prompts(self.tokenizer, self.head.prompts(list(tasks), state), cfg.max_text_len)
        return {"images": torch.stack(views, dim=2), "frame_pad": pads.to(device), "state": state,
                "text_ids": ids.to(device), "text_valid": valid.to(device),
                "head_inputs": {k: batch[k] for k in self.head.batch_keys if k in batch}}

    def fit_image_size(self, key: str, img: torch.Tensor) -> torch.Tensor:
        """Float images (..., 3, H, W) in [0, 1] at the configured size: unchanged if they are, fitted
        with ``resize_with_pad`` under ``image_resize="pad"``, else a ``ValueError`` naming ``key``."""
        h, w = self.config.image_size
        if tuple(img.shape[-2:]) == (h, w):
            return img
        if self.config.image_resize != "pad":
            raise ValueError(f"{key}: images are {tuple(img.shape[-2:])}, the policy takes {(h, w)} "
                             "(image_resize='pad' fits other sizes)")
        lead = img.shape[:-3]
        return resize_with_pad(img.reshape(-1, *img.shape[-3:]), h, w).reshape(*lead, img.shape[-3], h, w)

    def _vector(self, batch: Mapping[str, Any], key: str, b: int, dim: int, max_dim: int) -> torch.Tensor:
        if key not in batch:
            raise ValueError(f"batch is missing {key!r}")
        x = torch.as_tensor(batch[key])
        if tuple(x.shape) != (b, dim):
            raise ValueError(f"{key}: expected shape (B, {key.split('.')[-1]}_dim) = {(b, dim)}, got {tuple(x.shape)}")
        x = x.to(self.device, torch.float32)
        if not torch.isfinite(x).all():
            raise ValueError(f"{key} contains NaN or inf")
        x = self.normalizer.normalize(key, x)
        return torch.nn.functional.pad(x, (0, max_dim - dim))

    def prepare_actions(self, batch: Mapping[str, Any], b: int) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.config
        if ACTION_KEY not in batch:
            raise ValueError("batch is missing 'action' (B, H, D) for training")
        a = torch.as_tensor(batch[ACTION_KEY])
        expect = (b, cfg.action_horizon, cfg.action_dim)
        if tuple(a.shape) != expect:
            hint = f" (action_dim {a.shape[-1]} > configured {cfg.action_dim})" if a.ndim == 3 and a.shape[-1] > cfg.action_dim else ""
            raise ValueError(f"action: expected shape (B, H, D) = {expect}, got {tuple(a.shape)}{hint}")
        a = a.to(self.device, torch.float32)
        if not torch.isfinite(a).all():
            raise ValueError("action contains NaN or inf")
        a = torch.nn.functional.pad(self.normalizer.normalize(ACTION_KEY, a), (0, cfg.max_action_dim - cfg.action_dim))
        mask = torch.zeros(b, cfg.action_horizon, cfg.max_action_dim, device=self.device)
        mask[..., : cfg.action_dim] = 1.0
        pad = batch.get("action_is_pad")
        if pad is not None:
            pad = torch.as_tensor(pad).bool().to(self.device)
            if tuple(pad.shape) != (b, cfg.action_horizon):
                raise ValueError(f"action_is_pad: expected shape {(b, cfg.action_horizon)}, got {tuple(pad.shape)}")
            mask = mask * (~pad)[..., None]
        return a, mask

    # ------------------------------------------------------------------------------------------
    # model
    # ------------------------------------------------------------------------------------------
    def encode(self, obs: dict[str, torch.Tensor]) -> context.Prefix:
        return context.encode(self.backbone, self.config, obs["images"], obs["frame_pad"], obs["text_ids"],
                              obs["text_valid"], checkpoint=self.gradient_checkpointing and self.training)

    def forward(self, batch: Mapping[str, Any], noise: torch.Tensor | None = None,
                time: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        obs = self.prepare_observation(batch)
        actions, mask = self.prepare_actions(batch, obs["state"].shape[0])
        prefix = self.encode(obs)
        loss = self.head.loss(self.backbone, prefix, obs["state"], actions, mask, noise=noise, t=time,
                              checkpoint=self.gradient_checkpointing, **obs["head_inputs"])
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def predict_action_chunk(self, batch: Mapping[str, Any], noise: torch.Tensor | None = None,
                             hold_action: torch.Tensor | None = None, rtc: RTCInputs | None = None) -> torch.Tensor:
        """(B, H, action_dim) un-normalized actions. The same ``noise`` (B, H, max_action_dim) gives the same actions.

        ``hold_action`` (B, action_dim): the last executed action, which a head with a "hold" fallback
        (FAST) repeats when decoding fails; ``select_action`` passes it itself. ``rtc``: real-time
        chunking (``contextvla.heads.rtc.RTCInputs``: the previous chunk's left-over raw actions and
        the inference delay); flow and DiT heads only. ``rtc=None``, or no left-over, is plain sampling."""
        obs = self.prepare_observation(batch)
        return self.decode(self.encode(obs), obs["state"], noise, hold_action=hold_action, rtc=rtc,
                           **obs["head_inputs"])

    def decode(self, prefix: context.Prefix, state: torch.Tensor, noise: torch.Tensor | None = None,
               hold_action: torch.Tensor | None = None, rtc: RTCInputs | None = None,
               **head_inputs: Any) -> torch.Tensor:
        """Head output for a computed prefix, un-normalized to (B, H, action_dim).
        ``head_inputs``: the head's ``batch_keys`` entries (e.g. the DiT's ``embodiment_id``)."""
        if hold_action is not None and self.head.uses_hold:
            hold = torch.as_tensor(hold_action, dtype=torch.float32, device=state.device)
            head_inputs["hold"] = self.normalizer.normalize(ACTION_KEY, hold)
        if rtc is not None:
            guide = self.rtc_guide(rtc, state.shape[0], state.device)
            if guide is not None:
                head_inputs["guide"] = guide
        x = self.head.predict(self.backbone, prefix, state, noise, **head_inputs)
        return self.normalizer.unnormalize(ACTION_KEY, x[..., : self.config.action_dim])

    def rtc_guide(self, rtc: RTCInputs, batch: int, device: torch.device):
        """Check ``rtc`` against this policy and build the head's guide (normalized target + weights)."""
        self.head.require_rtc()
        cfg = self.config
        return make_guide(rtc, batch=batch, horizon=cfg.action_horizon, action_dim=cfg.action_dim,
                          max_action_dim=cfg.max_action_dim, device=device,
                          normalize=lambda a: self.normalizer.normalize(ACTION_KEY, a))

    # ------------------------------------------------------------------------------------------
    # deployment: one control step at a time
    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        self._history.reset()
        self._queue.clear()
        self._last_action = None

    def push_observation(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """Add one control step's frames to the history; returns the current multi-frame batch."""
        frames = {}
        for cam in self.config.cameras:
            key = IMAGE_KEY.format(cam)
            if key not in obs:
                raise ValueError(f"observation is missing {key!r} (policy cameras {list(self.config.cameras)})")
            img = torch.as_tensor(obs[key])
            if img.ndim != 4:
                raise ValueError(f"{key}: select_action expects one frame per sample (B, C, H, W), got {tuple(img.shape)}")
            frames[key] = img
        self._history.push(frames)
        items, pads = self._history.window()
        batch: dict[str, Any] = {k: v for k, v in obs.items() if not k.startswith("observation.images.")}
        b = next(iter(frames.values())).shape[0]
        for key in frames:
            batch[key] = torch.stack([it[key] for it in items], dim=1)
            batch[key + "_is_pad"] = torch.tensor(pads, dtype=torch.bool).expand(b, -1)
        return batch

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any], noise: torch.Tensor | None = None) -> torch.Tensor:
        """One control step: push the frame, return the next action (B, action_dim)."""
        batch = self.push_observation(obs)
        if not self._queue:
            chunk = self.predict_action_chunk(batch, noise=noise, hold_action=self._last_action)
            self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        self._last_action = self._queue.popleft()
        return self._last_action

    # ------------------------------------------------------------------------------------------
    # persistence
    # ------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        if any(".lora_A." in n for n, _ in self.named_parameters()):
            raise ValueError("this policy carries LoRA adapters: save them with contextvla.adapters.save_adapter_dir "
                             "(what the trainer writes) or fold them in first with contextvla.adapters.merge_lora")
        d = self.save_metadata(directory)
        save_model(self, str(d / WEIGHTS_NAME))
        return d

    def save_metadata(self, directory: str | Path) -> Path:
        """Everything of a policy directory but the weights: config, normalization stats, head assets."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.config.to_json(d / CONFIG_NAME)
        self.head.save_assets(d)  # e.g. the FAST tokenizer
        if self.normalizer.stats:
            (d / STATS_NAME).write_text(json.dumps(self.normalizer.stats, indent=2) + "\n")
        return d

    @classmethod
    def from_pi0(cls, path_or_repo_id: str | Path, **overrides: Any) -> "ContextVLAPolicy":
        """Build the ``pi0`` preset and load a pi0 checkpoint (LeRobot or openpi PyTorch layout); see ``pretrained.py``."""
        from .pretrained import load_pi0

        return load_pi0(path_or_repo_id, **overrides)

    @classmethod
    def from_paligemma(cls, path_or_repo_id: str | Path, **overrides: Any) -> "ContextVLAPolicy":
        """Backbone from a plain Hugging Face PaliGemma checkpoint, freshly initialised action expert."""
        from .pretrained import load_paligemma

        return load_paligemma(path_or_repo_id, **overrides)

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location: str | torch.device = "cpu",
                        **overrides: Any) -> "ContextVLAPolicy":
        d = Path(directory)
        from .adapters import is_adapter_dir

        if is_adapter_dir(d):  # a LoRA checkpoint: its base rebuilt and checked, the adapters added (needs peft)
            from .adapters import load_adapter_dir

            return load_adapter_dir(d, map_location=map_location, **overrides)
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (d / name).is_file():
                raise FileNotFoundError(f"{d / name} not found: not a contextvla checkpoint directory")
        config = ContextVLAConfig.from_json(d / CONFIG_NAME)
        head_assets = checkpoint_overrides(config, d)  # e.g. the FAST tokenizer saved in the checkpoint
        if head_assets:
            config = config.replace(**head_assets)
        if overrides:
            config = config.replace(**overrides)
        stats = json.loads((d / STATS_NAME).read_text()) if (d / STATS_NAME).is_file() else None
        policy = cls(config, stats, load_backbone_weights=False)
        from .pretrained import cast_like_file, uniform_stack_dtypes

        cast_like_file(policy, d / WEIGHTS_NAME)  # a bf16 checkpoint stays bf16
        load_model(policy, str(d / WEIGHTS_NAME), strict=True, device=str(map_location))
        uniform_stack_dtypes(policy)  # a stack mixing bf16 (frozen) and fp32 (trained) matrices runs in fp32
        return policy.to(map_location)
