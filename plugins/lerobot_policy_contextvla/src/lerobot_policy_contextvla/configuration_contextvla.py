"""``--policy.type=contextvla``: LeRobot's view of a :class:`contextvla.ContextVLAConfig`.

The LeRobot config holds what LeRobot's tools read (features, normalization mapping, delta indices,
optimizer and scheduler presets, device) and the ContextVLA fields a user sets on the command line
(``--policy.mode``, ``--policy.num_frames`` ...). Everything else of the model comes from a
``contextvla`` preset (``--policy.preset=tiny|demo|small|pi0|...``) and ``--policy.overrides``
(a JSON dict of any other ``contextvla.ContextVLAConfig`` field, nested dicts allowed).

Resolution (``__post_init__``): the base is ``core`` when it is set (a saved checkpoint carries the
complete resolved ``ContextVLAConfig`` there, so it does not depend on preset definitions), else the
preset; ``overrides`` apply on top, then every field below that is not None. The fields are then
filled with the resolved values, so a saved ``config.json`` shows them. The dataset's features
(cameras, state and action sizes) are added by :meth:`ContextVLAConfig.core_config` when the
policy is built, as ``contextvla train`` takes them from the dataset (docs/CONTRACTS.md).

Normalization runs in LeRobot's processor steps (``normalization_mapping``, statistics saved with
the processors), so the inner model is built with identity normalization.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig

from contextvla import ContextVLAConfig as CoreConfig
from contextvla.data.windows import chunk_deltas, frame_deltas

IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"
IDENTITY = {STATE_KEY: "identity", ACTION_KEY: "identity"}

# plugin field -> ContextVLAConfig field (LeRobot's names where LeRobot has one: chunk_size)
CORE_FIELDS: dict[str, str] = {
    "mode": "mode",
    "num_frames": "num_frames",
    "frame_stride": "frame_stride",
    "compress_layer": "compress_layer",
    "action_head": "action_head",
    "chunk_size": "action_horizon",
    "n_action_steps": "n_action_steps",
    "num_inference_steps": "num_inference_steps",
    "max_state_dim": "max_state_dim",
    "max_action_dim": "max_action_dim",
    "tokenizer": "tokenizer",
    "max_text_len": "max_text_len",
    "image_size": "image_size",
    "image_resize": "image_resize",
}


@PreTrainedConfig.register_subclass("contextvla")
@dataclass
class ContextVLAConfig(PreTrainedConfig):
    # --- the model: a contextvla preset, then overrides, then the explicit fields below ----------
    preset: str = "tiny"
    overrides: dict[str, Any] = field(default_factory=dict)
    core: dict[str, Any] | None = None  # the resolved contextvla config (written by the plugin; authoritative base)
    mode: str | None = None  # single | full | full_causal | contextvla | drop | mem
    num_frames: int | None = None  # frames per window (history + current)
    frame_stride: int | None = None  # control steps between two frames of the window
    compress_layer: int | None = None  # n: the past frames are pooled into the context token at block n
    action_head: str | None = None  # flow | fast | dit
    chunk_size: int | None = None  # H, contextvla's action_horizon
    n_action_steps: int | None = None  # actions executed from each chunk
    num_inference_steps: int | None = None
    max_state_dim: int | None = None
    max_action_dim: int | None = None
    tokenizer: str | None = None  # bytes | words | a Hugging Face tokenizer dir
    max_text_len: int | None = None
    image_size: list[int] | None = None  # [height, width]
    image_resize: str | None = None  # off (a shape error) | pad (resize_with_pad, pi0's)
    # start from these weights when the policy is built fresh: "pi0:<dir>" (a LeRobot or openpi pi0
    # checkpoint, contextvla.weights.pi0.load_pi0) or a contextvla checkpoint directory
    init_from: str | None = None
    init_dtype: str = "float32"  # dtype the init_from pi0 weights are loaded in (float32 | bfloat16)
    # select_action / single-frame predict_action_chunk run through contextvla.inference.StreamingPolicy
    # (the past frames' work cached across control steps; the same actions as without it)
    streaming: bool = True

    # --- LeRobot ---------------------------------------------------------------------------
    n_obs_steps: int = 0  # derived: the frames of the window (0 = fill in; another value must match)
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    optimizer_lr: float = 2.5e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-10
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 1_000
    scheduler_decay_steps: int = 30_000
    scheduler_decay_lr: float = 2.5e-6

    def __post_init__(self) -> None:
        super().__post_init__()
        # the fields given (CLI / JSON) before they are filled in: what init_from passes to the loader
        self._explicit = {k: getattr(self, k) for k in CORE_FIELDS if getattr(self, k) is not None}
        try:
            resolved = self.base_core_config()
        except (TypeError, ValueError) as e:
            raise ValueError(f"--policy (type contextvla, preset {self.preset!r}): {e}") from e
        for name, core_name in CORE_FIELDS.items():
            value = getattr(resolved, core_name)
            setattr(self, name, list(value) if isinstance(value, tuple) else value)
        frames = resolved.input_frames
        if self.n_obs_steps not in (0, frames):
            raise ValueError(f"n_obs_steps={self.n_obs_steps} but the policy reads {frames} frame(s) per camera "
                             f"(mode={resolved.mode!r}, num_frames={resolved.num_frames}); set --policy.num_frames "
                             "instead (n_obs_steps follows it)")
        self.n_obs_steps = frames
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) > chunk_size ({self.chunk_size})")

    # ------------------------------------------------------------------------------------------
    def base_core_config(self) -> CoreConfig:
        """The resolved contextvla config before the dataset's features are added."""
        base = CoreConfig.from_dict(self.core) if self.core else CoreConfig.from_preset(self.preset)
        explicit = {CORE_FIELDS[k]: getattr(self, k) for k in CORE_FIELDS if getattr(self, k) is not None}
        return base.replace(**self.overrides).replace(**explicit)

    def core_config(self) -> CoreConfig:
        """The inner model's config: the resolved one, with the features' cameras / state / action
        sizes (max dims raised to them) and identity normalization (LeRobot's processor normalizes)."""
        cfg = self.base_core_config()
        cams = self.camera_names
        if not cams:
            raise ValueError("the policy has no camera input features (observation.images.<camera>); "
                             f"input_features: {sorted(self.input_features or {})}")
        state = (self.input_features or {}).get(STATE_KEY)
        if state is None:
            raise ValueError(f"the policy needs {STATE_KEY!r} among its input features; "
                             f"input_features: {sorted(self.input_features or {})}")
        action = (self.output_features or {}).get(ACTION_KEY)
        if action is None:
            raise ValueError(f"the policy needs {ACTION_KEY!r} among its output features; "
                             f"output_features: {sorted(self.output_features or {})}")
        state_dim, action_dim = int(state.shape[-1]), int(action.shape[-1])
        return cfg.replace(cameras=list(cams), state_dim=state_dim, action_dim=action_dim,
                           max_state_dim=max(cfg.max_state_dim, state_dim),
                           max_action_dim=max(cfg.max_action_dim, action_dim), normalization=dict(IDENTITY))

    def adopt(self, core: CoreConfig) -> None:
        """Make ``core`` (the built model's config) this config's base, and the fields its values."""
        self.core = core.to_dict()
        for name, core_name in CORE_FIELDS.items():
            value = getattr(core, core_name)
            setattr(self, name, list(value) if isinstance(value, tuple) else value)

    def explicit_core_overrides(self) -> dict[str, Any]:
        """``overrides`` and the fields the user gave, as contextvla config overrides (for ``init_from``)."""
        given = getattr(self, "_explicit", {})
        out = dict(self.overrides)
        out.update({CORE_FIELDS[k]: v for k, v in given.items()})
        return out

    @property
    def camera_names(self) -> list[str]:
        return [k[len(IMAGE_PREFIX):] for k in self.image_features]

    # --- LeRobot's abstract API --------------------------------------------------------------
    def validate_features(self) -> None:
        """Check the features against the model: every image at ``image_size`` (unless
        ``image_resize='pad'``), a state and an action feature (errors name keys and shapes)."""
        h, w = self.image_size
        for key, ft in self.image_features.items():
            if tuple(ft.shape[-2:]) != (h, w) and self.image_resize != "pad":
                raise ValueError(f"{key}: the dataset's images are {tuple(ft.shape)} (C, H, W), the policy takes "
                                 f"{(h, w)}; set --policy.image_size=[{ft.shape[-2]},{ft.shape[-1]}] or "
                                 "--policy.image_resize=pad")
        self.core_config()  # raises naming what is missing

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """The history window, oldest first: [-(T-1)s, ..., -s, 0] (None for one frame)."""
        if self.n_obs_steps == 1:
            return None
        return frame_deltas(self.n_obs_steps, self.frame_stride)

    @property
    def action_delta_indices(self) -> list[int]:
        return chunk_deltas(self.chunk_size)

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, betas=self.optimizer_betas, eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(peak_lr=self.optimizer_lr, decay_lr=self.scheduler_decay_lr,
                                                    num_warmup_steps=self.scheduler_warmup_steps,
                                                    num_decay_steps=self.scheduler_decay_steps)


def features_from_core(cfg: CoreConfig) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    """(input_features, output_features) of a contextvla config, as LeRobot describes them."""
    h, w = cfg.image_size
    inputs = {IMAGE_PREFIX + c: PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w)) for c in cfg.cameras}
    inputs[STATE_KEY] = PolicyFeature(type=FeatureType.STATE, shape=(cfg.state_dim,))
    return inputs, {ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(cfg.action_dim,))}
