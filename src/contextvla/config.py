"""Typed configuration for ContextVLA policies, and the named presets.

Everything here is plain data: dataclasses that round-trip through JSON (``to_dict`` /
``from_dict``). Nothing in this module imports the rest of the package.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MODES = ("single", "full", "contextvla", "drop")
ACTION_HEADS = ("flow", "fast", "dit")
NORM_MODES = ("mean_std", "quantile", "identity")


@dataclass
class VisionConfig:
    """SigLIP vision tower dimensions."""

    hidden_size: int = 1152
    intermediate_size: int = 4304
    num_hidden_layers: int = 27
    num_attention_heads: int = 16
    patch_size: int = 14


@dataclass
class GemmaConfig:
    """Dimensions of a Gemma decoder stack (the VLM's language model or the action expert)."""

    hidden_size: int = 2048
    intermediate_size: int = 16384
    num_hidden_layers: int = 18
    num_attention_heads: int = 8
    num_key_value_heads: int = 1
    head_dim: int = 256
    rope_theta: float = 10000.0
    rms_norm_eps: float = 1e-6


@dataclass
class BackboneConfig:
    """The VLM backbone: which family, its dimensions, where its weights come from."""

    family: str = "paligemma"
    vision: VisionConfig = field(default_factory=VisionConfig)
    text: GemmaConfig = field(default_factory=GemmaConfig)
    vocab_size: int = 257152
    # A local directory or hub id to load weights from (``from_pretrained``); None = random init.
    pretrained: str | None = None


@dataclass
class ConventionsConfig:
    """Conventions that silently break robot runs when two sides disagree.

    They are saved with every checkpoint and dataset and compared when the two meet.
    ``None`` means "not declared" (nothing to compare).
    """

    image_orientation: str | None = None  # e.g. "upright" or "rot180"
    gripper: str | None = None  # e.g. "+1=close" or "+1=open"
    action_space: str | None = None  # e.g. "ee_pos_abs", "joint_pos_abs", "ee_delta"
    fps: float | None = None


@dataclass
class ContextVLAConfig:
    """Configuration of a ContextVLA policy.

    Field names follow LeRobot where LeRobot has one (``n_action_steps``, ``chunk`` = ``action_horizon``).
    """

    preset: str = "custom"
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    expert: GemmaConfig = field(
        default_factory=lambda: GemmaConfig(hidden_size=1024, intermediate_size=4096)
    )
    # --- the method -------------------------------------------------------------------------
    mode: str = "contextvla"  # single | full | contextvla | drop
    num_frames: int = 8  # k + 1 (history + current)
    frame_stride: int = 1  # control steps between two consecutive frames of the window
    compress_layer: int = 2  # n: past frames are pooled into one context token at the input of block n
    cameras: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb")
    image_size: tuple[int, int] = (224, 224)  # (height, width)
    # --- robot ------------------------------------------------------------------------------
    state_dim: int = 8
    action_dim: int = 7
    max_state_dim: int = 32
    max_action_dim: int = 32
    action_horizon: int = 50  # H
    n_action_steps: int = 50  # actions executed from each predicted chunk
    # --- decoder ----------------------------------------------------------------------------
    action_head: str = "flow"  # flow | fast | dit
    num_inference_steps: int = 10
    # --- language ---------------------------------------------------------------------------
    tokenizer: str = "bytes"  # "bytes" (built in, no download) or a HF tokenizer dir / hub id
    max_text_len: int = 48
    # --- normalization (per feature) --------------------------------------------------------
    normalization: dict[str, str] = field(
        default_factory=lambda: {"observation.state": "mean_std", "action": "mean_std"}
    )
    conventions: ConventionsConfig = field(default_factory=ConventionsConfig)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(int(s) for s in self.image_size)  # type: ignore[assignment]
        self.validate()

    # ------------------------------------------------------------------------------------------
    @property
    def num_layers(self) -> int:
        return self.backbone.text.num_hidden_layers

    @property
    def past_layers(self) -> int:
        """How many backbone blocks the past frames go through (0 when there are none)."""
        if self.mode == "single" or self.num_frames == 1:
            return 0
        if self.mode == "full":
            return self.num_layers
        return self.compress_layer

    @property
    def input_frames(self) -> int:
        """Frames a batch must carry per camera (``single`` only ever looks at the current one)."""
        return 1 if self.mode == "single" else self.num_frames

    @property
    def tokens_per_view(self) -> int:
        p = self.backbone.vision.patch_size
        return (self.image_size[0] // p) * (self.image_size[1] // p)

    def validate(self) -> None:
        def bad(msg: str) -> None:
            raise ValueError(f"ContextVLAConfig: {msg}")

        if self.mode not in MODES:
            bad(f"mode={self.mode!r} is not one of {MODES}")
        if self.action_head not in ACTION_HEADS:
            bad(f"action_head={self.action_head!r} is not one of {ACTION_HEADS}")
        if self.num_frames < 1:
            bad(f"num_frames={self.num_frames} must be >= 1")
        if self.frame_stride < 1:
            bad(f"frame_stride={self.frame_stride} must be >= 1")
        if self.mode in ("contextvla", "drop") and not 1 <= self.compress_layer < self.num_layers:
            bad(
                f"compress_layer={self.compress_layer} must be in [1, {self.num_layers - 1}] "
                f"(the backbone has {self.num_layers} blocks)"
            )
        if not self.cameras:
            bad("cameras must name at least one camera")
        if len(set(self.cameras)) != len(self.cameras):
            bad(f"cameras has duplicates: {self.cameras}")
        p = self.backbone.vision.patch_size
        if self.image_size[0] % p or self.image_size[1] % p:
            bad(f"image_size={self.image_size} is not a multiple of the patch size {p}")
        if self.image_size[0] != self.image_size[1]:
            bad(f"image_size={self.image_size}: SigLIP needs square images")
        if self.state_dim > self.max_state_dim:
            bad(f"state_dim={self.state_dim} exceeds max_state_dim={self.max_state_dim}")
        if self.action_dim > self.max_action_dim:
            bad(f"action_dim={self.action_dim} exceeds max_action_dim={self.max_action_dim}")
        if not 1 <= self.n_action_steps <= self.action_horizon:
            bad(f"n_action_steps={self.n_action_steps} must be in [1, action_horizon={self.action_horizon}]")
        for key, mode in self.normalization.items():
            if mode not in NORM_MODES:
                bad(f"normalization[{key!r}]={mode!r} is not one of {NORM_MODES}")
        t, e = self.backbone.text, self.expert
        if self.action_head == "flow" and (
            t.num_attention_heads,
            t.num_key_value_heads,
            t.head_dim,
            t.num_hidden_layers,
        ) != (e.num_attention_heads, e.num_key_value_heads, e.head_dim, e.num_hidden_layers):
            bad(
                "the flow expert shares attention with the backbone: heads, kv heads, head_dim and depth "
                f"must match (backbone {t.num_attention_heads}/{t.num_key_value_heads}/{t.head_dim}/"
                f"{t.num_hidden_layers}, expert {e.num_attention_heads}/{e.num_key_value_heads}/"
                f"{e.head_dim}/{e.num_hidden_layers})"
            )

    # ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ContextVLAConfig":
        return _from_dict(cls, d)

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_json(cls, path: str | Path) -> "ContextVLAConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))

    def replace(self, **overrides: Any) -> "ContextVLAConfig":
        """A copy with fields replaced; nested fields take dicts (``backbone={"pretrained": ...}``)."""
        d = self.to_dict()
        _merge(d, overrides)
        return ContextVLAConfig.from_dict(d)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> "ContextVLAConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}")
        d = cls().to_dict()
        _merge(d, PRESETS[name]())
        d["preset"] = name
        _merge(d, overrides)
        return cls.from_dict(d)


def _merge(d: dict[str, Any], overrides: dict[str, Any]) -> None:
    for k, v in overrides.items():
        if k not in d:
            raise ValueError(f"unknown config field {k!r}; known: {sorted(d)}")
        if isinstance(d[k], dict) and isinstance(v, dict) and k != "normalization":
            _merge(d[k], v)
        else:
            d[k] = v


def _from_dict(cls: type, d: dict[str, Any]) -> Any:
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__}: expected a dict, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}")
    kwargs = {}
    for name, value in d.items():
        sub = _NESTED.get((cls.__name__, name))
        kwargs[name] = _from_dict(sub, value) if sub is not None and isinstance(value, dict) else value
    return cls(**kwargs)


_NESTED: dict[tuple[str, str], type] = {
    ("ContextVLAConfig", "backbone"): BackboneConfig,
    ("ContextVLAConfig", "expert"): GemmaConfig,
    ("ContextVLAConfig", "conventions"): ConventionsConfig,
    ("BackboneConfig", "vision"): VisionConfig,
    ("BackboneConfig", "text"): GemmaConfig,
}


# ----------------------------------------------------------------------------------------------
# Presets. Each returns a plain dict of overrides on the dataclass defaults (JSON-shaped).
# ----------------------------------------------------------------------------------------------
def _tiny() -> dict[str, Any]:
    # Seconds on a CPU; for tests. 4 backbone blocks so that n=2 splits them in half.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, patch_size=8),
            text=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=2,
                      num_key_value_heads=1, head_dim=16),
            vocab_size=1024,
        ),
        expert=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=4, num_attention_heads=2,
                    num_key_value_heads=1, head_dim=16),
        num_frames=4,
        cameras=["front", "wrist"],
        image_size=[32, 32],
        state_dim=4,
        action_dim=3,
        max_state_dim=8,
        max_action_dim=8,
        action_horizon=8,
        n_action_steps=4,
        num_inference_steps=4,
        max_text_len=48,
    )


def _small() -> dict[str, Any]:
    # A few million parameters, 64 px images with 16 px patches (16 tokens per view): trains on 2 CPU cores.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4, patch_size=16),
            text=dict(hidden_size=128, intermediate_size=512, num_hidden_layers=6, num_attention_heads=4,
                      num_key_value_heads=1, head_dim=32),
            vocab_size=1024,
        ),
        expert=dict(hidden_size=96, intermediate_size=384, num_hidden_layers=6, num_attention_heads=4,
                    num_key_value_heads=1, head_dim=32),
        num_frames=8,
        frame_stride=2,
        cameras=["front", "wrist"],
        image_size=[64, 64],
        state_dim=4,
        action_dim=4,
        max_state_dim=8,
        max_action_dim=8,
        action_horizon=10,
        n_action_steps=5,
        num_inference_steps=10,
        max_text_len=48,
    )


def _pi0() -> dict[str, Any]:
    # The real pi0 dimensions: PaliGemma-3B/224 (SigLIP so400m/14 + Gemma 2B) and the Gemma 300M action expert.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                        patch_size=14),
            text=dict(hidden_size=2048, intermediate_size=16384, num_hidden_layers=18, num_attention_heads=8,
                      num_key_value_heads=1, head_dim=256),
            vocab_size=257152,
        ),
        expert=dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=18, num_attention_heads=8,
                    num_key_value_heads=1, head_dim=256),
        num_frames=8,
        cameras=["base_0_rgb", "left_wrist_0_rgb"],
        image_size=[224, 224],
        state_dim=8,
        action_dim=7,
        max_state_dim=32,
        max_action_dim=32,
        action_horizon=50,
        n_action_steps=50,
        num_inference_steps=10,
        tokenizer="google/paligemma-3b-pt-224",
        max_text_len=48,
    )


PRESETS = {"tiny": _tiny, "small": _small, "cpu-small": _small, "pi0": _pi0}
