"""Typed configuration for ContextVLA policies (the named presets are ``presets/policy.py``).

Everything here is plain data: dataclasses that round-trip through JSON (``to_dict`` /
``from_dict``). Of the rest of the package this module reads only torch-free tables: the mode
table (``modes.MODES``), the registries of heads and backbones (``heads.HEADS``,
``backbones.BACKBONES``), which say which names are valid, and the presets (``presets.PRESETS``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .backbones import BACKBONES, VISION_MEMORY
from .heads import HEADS
from .heads.configs import HEAD_CONFIGS, DiTConfig, FastConfig, nest_flat_keys
from .modes import MODE_NAMES as MODES  # noqa: F401  (re-exported: the mode names)
from .modes import MODES as MODE_TABLE
from .modes import TO_N
from .presets import PRESETS
from .schema import ConfigError, build, merge

NORM_MODES = ("mean_std", "quantile", "identity")
NORM_STYLES = ("openpi", "lerobot")
IMAGE_RESIZE = ("off", "pad")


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
    # --- PaliGemma only: average-pool k x k vision-tower tokens into one before the projector (1 = none, as
    # PaliGemma / pi0). A finer patch then sees detail while the VLM keeps its token count (small presets).
    vision_pool: int = 1
    # --- Qwen2.5-VL only (family="qwen2_5_vl", see backbones/qwen2_5_vl.py; PaliGemma ignores these) ------
    # ``vision`` then describes the Qwen ViT (``patch_size``: its patches before merging) and ``text`` the
    # Qwen2 decoder (``head_dim`` must be hidden_size / num_attention_heads; q/k/v have biases).
    spatial_merge_size: int = 2  # m: m x m ViT patches merge into one LLM token (tokens/view = (H/(p*m)) * (W/(p*m)))
    temporal_patch_size: int = 2  # a still image is repeated this many times (depth of the ViT's Conv3d)
    window_size: int = 112  # side of the ViT's attention windows, in pixels
    fullatt_block_indexes: list[int] = field(default_factory=lambda: [7, 15, 23, 31])  # ViT blocks with full attention
    mrope_section: list[int] = field(default_factory=lambda: [16, 24, 24])  # (t, h, w) shares of head_dim / 2
    tie_word_embeddings: bool = False  # lm_head is embed_tokens (Qwen2.5-VL-3B base: True; official ContextVLA: False)

    @property
    def token_patch_size(self) -> int:
        """Pixels per side of one LLM image token: the ViT patch, times the merge for Qwen2.5-VL."""
        return self.vision.patch_size * (self.spatial_merge_size if self.family == "qwen2_5_vl" else self.vision_pool)

    def problems(self) -> list[str]:
        """What is wrong with the backbone fields (empty if nothing)."""
        problem = BACKBONES.problem(self.family)
        if problem:
            return [problem]
        if self.vision_pool < 1:
            return [f"backbone.vision_pool={self.vision_pool} must be >= 1"]
        if self.family != "qwen2_5_vl":
            return []
        if self.vision_pool != 1:
            return [f"backbone.vision_pool={self.vision_pool}: Qwen2.5-VL merges its patches itself "
                    "(spatial_merge_size); vision_pool is for PaliGemma"]
        t, out = self.text, []
        if t.hidden_size % t.num_attention_heads or t.head_dim != t.hidden_size // t.num_attention_heads:
            out.append(f"qwen2_5_vl: text.head_dim={t.head_dim} must equal text.hidden_size / num_attention_heads "
                       f"({t.hidden_size} / {t.num_attention_heads}); Qwen2 derives it")
        if t.num_attention_heads % t.num_key_value_heads:
            out.append(f"qwen2_5_vl: num_attention_heads={t.num_attention_heads} is not a multiple of "
                       f"num_key_value_heads={t.num_key_value_heads}")
        if len(self.mrope_section) != 3 or sum(self.mrope_section) != t.head_dim // 2:
            out.append(f"qwen2_5_vl: mrope_section={self.mrope_section} must be 3 sizes (t, h, w) summing to "
                       f"head_dim / 2 = {t.head_dim // 2}")
        if self.window_size % self.token_patch_size:
            out.append(f"qwen2_5_vl: window_size={self.window_size} is not a multiple of patch_size * "
                       f"spatial_merge_size = {self.token_patch_size}")
        return out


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
    mode: str = "contextvla"  # single | full | full_causal | contextvla | drop | mem (see context.py)
    num_frames: int = 8  # k + 1 (history + current)
    frame_stride: int = 1  # control steps between two consecutive frames of the window
    compress_layer: int = 2  # n: past frames are pooled into one context token at the input of block n
    # False: the action decoder attends to no past-frame token (in blocks < n the expert otherwise reads
    # the past frames' keys, as pi0's shared attention does), so the past reaches it only through m and
    # the current tokens. A diagnostic on trained weights or a training variant (context.decoder_keys).
    decoder_sees_past: bool = True
    # --- mode="mem": MEM-style video memory in the SigLIP tower (backbones/siglip_memory.py) ----
    # Vision layer i (0-based) is a space-time layer when (i + 1) % mem_temporal_every == 0. The
    # reference (LeRobot pi05 ``use_visual_memory``, after MEM) uses 4, with ``memory_frames=6`` and
    # ``memory_stride=30`` (one second at 30 fps): here ``num_frames`` and ``frame_stride``, shared
    # with the other modes so that every mode sees the same history window.
    mem_temporal_every: int = 4
    cameras: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb")
    image_size: tuple[int, int] = (224, 224)  # (height, width)
    # images of another size: "off" = a shape error; "pad" = resize_with_pad to image_size (pi0 / openpi:
    # aspect kept, bilinear, centred black padding; see image_resize.py). load_pi0 sets "pad".
    image_resize: str = "off"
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
    # --- the head-specific fields, one typed sub-config per head (heads/configs.py): validated for the
    # head in use only; the flat keys of older configs (fast_tokenizer, dit_backbone_layers, ...) still load
    fast: FastConfig = field(default_factory=FastConfig)  # action_head="fast" (heads/fast.py)
    dit: DiTConfig = field(default_factory=DiTConfig)  # action_head="dit" (heads/dit.py)
    # --- language ---------------------------------------------------------------------------
    tokenizer: str = "bytes"  # "bytes" (built in, no download) or a HF tokenizer dir / hub id
    max_text_len: int = 48
    # --- normalization (per feature) --------------------------------------------------------
    normalization: dict[str, str] = field(
        default_factory=lambda: {"observation.state": "mean_std", "action": "mean_std"}
    )
    # where eps enters the formulas (normalize.py): "openpi" (also ours) or "lerobot" (its processors);
    # load_pi0 picks "lerobot" for statistics read from LeRobot's processor files or buffers
    normalization_style: str = "openpi"
    conventions: ConventionsConfig = field(default_factory=ConventionsConfig)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(int(s) for s in self.image_size)  # type: ignore[assignment]
        self.validate()

    # ------------------------------------------------------------------------------------------
    @property
    def num_layers(self) -> int:
        """Backbone blocks the policy runs: all of them, or the first ``dit.backbone_layers`` for the DiT head."""
        if self.action_head == "dit" and self.dit.backbone_layers is not None:
            return self.dit.backbone_layers
        return self.backbone.text.num_hidden_layers

    @property
    def mode_spec(self):
        """This mode's entry of the mode table (``modes.Mode``: rules, depth of the past, context token)."""
        return MODE_TABLE[self.mode]

    @property
    def past_layers(self) -> int:
        """How many backbone blocks the past frames go through (0 when there are none)."""
        return self.mode_spec.past_layers(self.num_frames, self.compress_layer, self.num_layers)

    @property
    def uses_memory(self) -> bool:
        """True when the past frames go through the vision tower's space-time layers (``mode="mem"``
        with a history); the VLM then sees the current frame only, as in ``single``."""
        return self.mode_spec.vision_memory and self.num_frames > 1

    @property
    def mem_temporal_layers(self) -> list[int]:
        """The vision layers with temporal attention in ``mode="mem"`` (empty otherwise or with one frame)."""
        if not self.uses_memory:
            return []
        n = self.backbone.vision.num_hidden_layers
        return [i for i in range(n) if (i + 1) % self.mem_temporal_every == 0]

    @property
    def input_frames(self) -> int:
        """Frames a batch must carry per camera (``single`` only ever looks at the current one)."""
        return self.num_frames if self.mode_spec.reads_history else 1

    @property
    def tokens_per_view(self) -> int:
        p = self.backbone.token_patch_size
        return (self.image_size[0] // p) * (self.image_size[1] // p)

    def validate(self) -> None:
        def bad(msg: str) -> None:
            raise ValueError(f"ContextVLAConfig: {msg}")

        if self.mode not in MODE_TABLE:
            bad(f"mode={self.mode!r} is not one of {tuple(MODE_TABLE)}")
        problem = HEADS.problem(self.action_head)
        if problem:
            bad(problem)
        if self.num_frames < 1:
            bad(f"num_frames={self.num_frames} must be >= 1")
        if self.frame_stride < 1:
            bad(f"frame_stride={self.frame_stride} must be >= 1")
        self._validate_heads(bad)
        self._validate_memory(bad)
        if not self.decoder_sees_past and self.past_layers == 0:
            bad(f"decoder_sees_past=False: mode={self.mode!r} with num_frames={self.num_frames} puts no past frame "
                "in the VLM blocks, so there is nothing to hide from the decoder (use contextvla, drop, full or "
                "full_causal with num_frames > 1)")
        if not self.decoder_sees_past and self.action_head == "dit":
            bad("decoder_sees_past=False: the dit head reads only the last block's [m, current frame, text], "
                "never a past frame's keys, so there is nothing to hide from it")
        if self.mode_spec.past == TO_N and not 1 <= self.compress_layer < self.num_layers:
            bad(
                f"compress_layer={self.compress_layer} must be in [1, {self.num_layers - 1}] "
                f"(the backbone has {self.num_layers} blocks)"
            )
        if not self.cameras:
            bad("cameras must name at least one camera")
        if len(set(self.cameras)) != len(self.cameras):
            bad(f"cameras has duplicates: {self.cameras}")
        for problem in self.backbone.problems():
            bad(problem)
        p = self.backbone.token_patch_size
        if self.image_size[0] % p or self.image_size[1] % p:
            bad(f"image_size={self.image_size} is not a multiple of the patch size {p}")
        if self.image_size[0] != self.image_size[1]:
            bad(f"image_size={self.image_size}: SigLIP needs square images")
        if self.image_resize not in IMAGE_RESIZE:
            bad(f"image_resize={self.image_resize!r} is not one of {IMAGE_RESIZE}")
        if self.state_dim > self.max_state_dim:
            bad(f"state_dim={self.state_dim} exceeds max_state_dim={self.max_state_dim}")
        if self.action_dim > self.max_action_dim:
            bad(f"action_dim={self.action_dim} exceeds max_action_dim={self.max_action_dim}")
        if not 1 <= self.n_action_steps <= self.action_horizon:
            bad(f"n_action_steps={self.n_action_steps} must be in [1, action_horizon={self.action_horizon}]")
        for key, mode in self.normalization.items():
            if mode not in NORM_MODES:
                bad(f"normalization[{key!r}]={mode!r} is not one of {NORM_MODES}")
        if self.normalization_style not in NORM_STYLES:
            bad(f"normalization_style={self.normalization_style!r} is not one of {NORM_STYLES}")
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

    def _validate_memory(self, bad) -> None:
        """The mode="mem" fields (``mem_temporal_every`` >= 1 whatever the mode, so a saved config stays valid)."""
        if not isinstance(self.mem_temporal_every, int) or self.mem_temporal_every < 1:
            bad(f"mem_temporal_every={self.mem_temporal_every!r} must be an int >= 1")
        if not self.mode_spec.vision_memory:
            return
        family = self.backbone.family
        if family in BACKBONES and not BACKBONES.has_trait(family, VISION_MEMORY):
            having = " or ".join(f"backbone.family={f!r}" for f in BACKBONES.with_trait(VISION_MEMORY))
            bad(f"mode={self.mode!r} needs a SigLIP vision tower ({having}), got backbone.family={family!r}: its "
                "vision tower has no space-time layers here (Qwen2.5-VL's ViT: window attention over merged "
                "patches, 2-D RoPE); use mode='contextvla' there")
        layers = self.backbone.vision.num_hidden_layers
        if self.mem_temporal_every > layers:
            bad(f"mem_temporal_every={self.mem_temporal_every} exceeds the vision tower's {layers} layers: no layer "
                f"would attend across frames (use 1..{layers}; the reference's 4 is for SigLIP's 27 layers)")

    def _validate_heads(self, bad) -> None:
        """The sub-config of the head in use (``heads/configs.py``); the other heads' fields are not checked."""
        head = HEAD_CONFIGS.get(self.action_head)
        if head is None:
            return
        sub = getattr(self, self.action_head)
        if not isinstance(sub, head):
            bad(f"{self.action_head} must be a {head.__name__}, got {sub!r}")
        for problem in sub.problems(self):
            bad(problem)

    # ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ContextVLAConfig:
        """The config a ``to_dict()`` (or a ``config.json``) describes; the flat head keys of older files
        (``dit_hidden_size``) are read into their sub-config (``heads.configs.nest_flat_keys``)."""
        if not isinstance(d, dict):
            raise ConfigError(f"ContextVLAConfig: expected a mapping, got {type(d).__name__}: {d!r}")
        return build(cls, nest_flat_keys(d))

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_json(cls, path: str | Path) -> ContextVLAConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def replace(self, **overrides: Any) -> ContextVLAConfig:
        """A copy with fields replaced; nested fields take dicts (``backbone={"pretrained": ...}``)."""
        d = self.to_dict()
        merge(d, nest_flat_keys(overrides), strict=True)
        return ContextVLAConfig.from_dict(d)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> ContextVLAConfig:
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}")
        d = cls().to_dict()
        merge(d, nest_flat_keys(PRESETS[name]()), strict=True)
        d["preset"] = name
        merge(d, nest_flat_keys(overrides), strict=True)
        return cls.from_dict(d)
