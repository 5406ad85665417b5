"""``ContextVLAPolicy`` for LeRobot: a ``PreTrainedPolicy`` around a :class:`contextvla.ContextVLAPolicy`.

LeRobot finds this class by convention (``configuration_contextvla.ContextVLAConfig`` ->
``modeling_contextvla.ContextVLAPolicy``). The inner model sits at ``self.model``, built with
identity normalization (LeRobot's processor steps normalize, see ``processor_contextvla``), so
``forward`` takes LeRobot's normalized training batch and ``predict_action_chunk`` /
``select_action`` return normalized actions that LeRobot's postprocessor un-normalizes.

History:

- training: LeRobot's dataset returns the window (the config's ``observation_delta_indices``) with
  its ``_is_pad`` masks; ``forward`` hands it to the inner model as is (state: the current one).
- deployment: ``select_action`` takes one frame per camera (B, C, H, W) per control step and keeps
  the window itself: with ``streaming=True`` (default) through
  :class:`contextvla.inference.StreamingPolicy` (frame history, action queue of ``n_action_steps``,
  the past frames' backbone work cached across steps), else through the inner model's own
  uncached ``select_action``. Both give the same actions.
- ``predict_action_chunk`` takes either a whole window (B, T, C, H, W), computed as is, or one frame
  per camera (what LeRobot's async policy server sends), which is pushed into the policy's own
  history as one control step (``StreamingPolicy.predict_chunk``).

Weights are the inner model's parameters under ``model.``; ``lerobot_policy_contextvla.convert``
moves checkpoints between this layout and contextvla's own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from contextvla import ContextVLAPolicy as CorePolicy

from . import batch as batching
from .configuration_contextvla import ContextVLAConfig


class ContextVLAPolicy(PreTrainedPolicy):
    config_class = ContextVLAConfig
    name = "contextvla"

    def __init__(self, config: ContextVLAConfig, dataset_stats: Any = None, dataset_meta: Any = None, *,
                 skip_init_from: bool = False, **kwargs: Any):
        super().__init__(config)
        config.validate_features()
        if config.init_from and not skip_init_from:
            from .init_from import load_initial

            core = load_initial(config)
        else:
            core = CorePolicy(config.core_config(), load_backbone_weights=not skip_init_from)
        config.adopt(core.config)  # what a checkpoint rebuilds (complete, independent of presets)
        self.model = core
        self._stream = None
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs: Any) -> "ContextVLAPolicy":
        """LeRobot's loader; the inner model is rebuilt from the saved ``core`` config (``init_from`` and
        pretrained backbone weights are not loaded again: the checkpoint holds every weight)."""
        kwargs.setdefault("skip_init_from", True)
        return super().from_pretrained(pretrained_name_or_path, **kwargs)

    # ------------------------------------------------------------------------------------------
    @property
    def core_config(self):
        return self.model.config

    def _core(self, batch: dict[str, Any]) -> dict[str, Any]:
        cfg = self.model.config
        return batching.to_core_batch(batch, list(cfg.cameras), cfg.input_frames)

    def _explained(self, error: ValueError, batch: dict[str, Any], training: bool = True) -> ValueError:
        cfg = self.model.config
        return batching.explain(error, batch, list(cfg.cameras), cfg.input_frames,
                                self.config.observation_delta_indices, training=training)

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """A new episode: the frame history, the action queue and the cached past are dropped."""
        self.model.reset()
        if self._stream is not None:
            self._stream.reset()

    @property
    def stream(self):
        """The deployment wrapper (created on first use; one per policy object)."""
        if self._stream is None:
            from contextvla.inference import StreamingPolicy

            self._stream = StreamingPolicy(self.model)
        return self._stream

    def forward(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                time: Tensor | None = None) -> tuple[Tensor, dict[str, Any]]:
        """The training loss on a (normalized) LeRobot batch; ``noise`` / ``time`` fix the flow's draws."""
        try:
            return self.model(self._core(batch), noise=noise, time=time)
        except ValueError as e:
            raise self._explained(e, batch) from e

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                             **kwargs: Any) -> Tensor:
        """(B, chunk_size, action_dim) normalized actions, for a window or for one control step's frames."""
        cfg = self.model.config
        try:
            if batching.single_frames(batch, list(cfg.cameras)) and cfg.input_frames > 1:
                return self.stream.predict_chunk(self._core(batch), noise=noise)
            return self.model.predict_action_chunk(self._core(batch), noise=noise)
        except ValueError as e:
            raise self._explained(e, batch, training=False) from e

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs: Any) -> Tensor:
        """One control step (one frame per camera): the next (B, action_dim) normalized action."""
        obs = dict(batch)
        state = obs.get("observation.state")
        if isinstance(state, torch.Tensor) and state.ndim == 3:  # a 1-step window from a dataset / env wrapper
            obs["observation.state"] = state[:, -1]
        try:
            if self.config.streaming:
                return self.stream.select_action(obs, noise=noise)
            return self.model.select_action(obs, noise=noise)
        except ValueError as e:
            raise self._explained(e, batch, training=False) from e

