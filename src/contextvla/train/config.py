"""``TrainConfig``: everything a training run needs, as plain data that round-trips through YAML/JSON.

Resolution order (later wins): the dataclass defaults, the named train preset
(:mod:`contextvla.presets`), the config file, then dotted command-line overrides such as
``optimizer.lr=1e-4`` or ``policy.num_frames=4``. Each layer is merged with the one merge rule and
the result built with the one builder of :mod:`contextvla.schema` (the same two the policy config
uses): mappings merge key by key, ``policy.normalization`` is replaced whole. ``policy`` holds overrides of the policy
preset ``policy_preset`` (a :class:`contextvla.config.ContextVLAConfig` preset); it is validated
by building the policy config (:meth:`TrainConfig.policy_config`).

Dataset features: ``cameras``, ``state_dim``, ``action_dim`` (and ``max_*_dim`` where they need more)
come from the dataset's ``meta/info.json`` unless ``policy`` names them; the policy preset's values
are defaults (see :mod:`contextvla.data.features`). ``dataset.conventions`` declares conventions a
dataset's ``info.json`` lacks (see :mod:`contextvla.data.conventions`).

Batch size semantics: ``batch_size`` is the *global* effective batch of one optimizer step. It is
split across ``world_size`` processes and ``grad_accum_steps`` micro-batches:
``per_device_batch = batch_size / (world_size * grad_accum_steps)`` (it must divide evenly), so
adding processes never duplicates samples or changes the optimization.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..heads.configs import nest_flat_keys
from ..schema import ConfigError, build, merge

__all__ = ["ConfigError", "TrainConfig", "load_config", "merge", "parse_override", "read_config_file", "resolve_dict"]

PRECISIONS = ("auto", "fp32", "bf16")
SCHEDULERS = ("cosine", "linear", "constant")
OPTIMIZERS = ("adamw",)
STRATEGIES = ("ddp", "fsdp")
DEVICES = ("auto", "cpu", "cuda")


@dataclass
class DatasetConventionsConfig:
    """Conventions of a dataset whose ``meta/info.json`` does not declare them (``dataset.conventions.*``).

    They are applied to the loaded metadata for this run (the files are not changed; ``contextvla
    dataset annotate`` writes them into the dataset), copied into the checkpoint and checked where the
    policy meets an env. A value that contradicts one the dataset declares is an error.
    """

    image_orientation: str | None = None  # how the dataset's images are stored: upright (row 0 = top), rot180, ...
    gripper: str | None = None  # +1=close | +1=open: what a gripper action of +1 does
    action_space: str | None = None  # what actions are: ee_pos_abs, ee_delta, joint_pos_abs, ...


@dataclass
class DataConfig:
    path: str | None = None  # local LeRobot v3.0 dataset directory or hub repo id (owner/name)
    revision: str | None = None  # hub revision (default: the v3.0 tag, else main)
    episodes: list[int] | None = None  # train on these episodes only (None = all)
    resize_images: bool = False  # resize frames to the policy's image_size while decoding
    stats_path: str | None = None  # normalization stats to use instead of meta/stats.json (LeRobot or openpi layout)
    compute_stats: bool = False  # recompute stats (one streaming pass) when meta/stats.json lacks what is needed
    num_workers: int = 2
    cache_frames: bool = False  # decode each episode's video once and keep the frames in memory (small datasets)
    shuffle: bool = True
    pin_memory: bool | None = None  # None = on CUDA only
    prefetch_factor: int = 2
    loader_timeout_s: float = 0.0  # > 0: a DataLoader worker silent this long stops the run, naming the batch
    verify: bool = True  # check the dataset (`contextvla dataset verify`, cheap level) before building the model
    skip_bad_episodes: bool = False  # train without the episodes that check finds errors in (instead of refusing)
    conventions: DatasetConventionsConfig = field(default_factory=DatasetConventionsConfig)


@dataclass
class OptimizerConfig:
    name: str = "adamw"
    lr: float = 2.5e-5  # peak learning rate
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-10
    decay_norms_and_biases: bool = True  # openpi decays every parameter; False exempts 1-D params


@dataclass
class SchedulerConfig:
    name: str = "cosine"  # cosine | linear | constant (all after linear warmup)
    warmup_steps: int = 1000
    decay_steps: int | None = None  # steps over which the lr decays (None = the run's `steps`)
    min_lr_ratio: float = 0.1  # final lr / peak lr (openpi: 2.5e-6 / 2.5e-5)


@dataclass
class FreezeConfig:
    vision_tower: bool = False  # the SigLIP image encoder
    projector: bool = False  # the image-to-text projector
    language_model: bool = False  # the VLM's Gemma decoder (and its embeddings)
    backbone: bool = False  # the whole VLM (all three above)
    patterns: list[str] = field(default_factory=list)  # extra regexes (re.search) over parameter names


BLOCK_LINEARS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
FROZEN_DTYPES = ("auto", "float32", "bfloat16")


@dataclass
class LoRAPartConfig:
    enabled: bool = True
    rank: int = 16
    alpha: float = 16.0  # LoRA scale = alpha / rank
    dropout: float = 0.0
    target_modules: list[str] = field(default_factory=lambda: list(BLOCK_LINEARS))  # decoder-block projections


@dataclass
class LoRAConfig:
    """LoRA through peft (``contextvla.adapters``). Defaults = openpi's ``gemma_2b_lora`` (VLM) and
    ``gemma_300m_lora`` (action expert): attention + MLP projections, rank 16 / 32, alpha = rank.
    The adapted parts' own weights are frozen; checkpoints hold only the trained tensors."""

    enabled: bool = False
    backbone: LoRAPartConfig = field(default_factory=lambda: LoRAPartConfig(rank=16, alpha=16.0))
    expert: LoRAPartConfig = field(default_factory=lambda: LoRAPartConfig(rank=32, alpha=32.0))

    def parts(self) -> dict[str, dict[str, Any]]:
        """The enabled parts as plain dicts (what ``contextvla.adapters`` and adapter_config.json take)."""
        return {name: dataclasses.asdict(part) for name, part in (("backbone", self.backbone), ("expert", self.expert))
                if part.enabled}


@dataclass
class EMAConfig:
    enabled: bool = False
    decay: float = 0.999
    warmup: bool = True  # effective decay min(decay, (1 + n) / (10 + n)) over the first updates
    update_every: int = 1  # optimizer steps between two EMA updates


@dataclass
class CheckpointConfig:
    every: int = 1000  # optimizer steps between checkpoints (0 = only at the end / on stop)
    keep_last: int = 3  # complete checkpoints kept (older ones are deleted); 0 = keep all
    save_final: bool = True  # write <run>/final (the policy, EMA weights if enabled)
    checksum: bool = True  # manifest.json with each file's sha256, checked before a checkpoint is resumed from


@dataclass
class LoggingConfig:
    every: int = 10  # optimizer steps between two log records (TensorBoard / wandb / metrics.jsonl)
    progress_bar: bool = True
    tensorboard: bool = True
    wandb: bool = False  # needs `pip install wandb`; imported only when enabled
    wandb_project: str = "contextvla"
    wandb_entity: str | None = None
    loss_curve: bool = True  # <run>/loss_curve.png at the end
    rank_logs: bool = False  # debug: <run>/rank_logs/rank<r>.jsonl with the sample indices each rank saw


@dataclass
class DistributedConfig:
    strategy: str = "ddp"  # ddp | fsdp (accelerate's FSDP on GPUs; FSDP2 applied by the trainer on CPU processes)
    find_unused_parameters: bool = True  # the flow head never reads the last backbone block's output
    fsdp_version: int = 1
    fsdp_sharding: str = "FULL_SHARD"  # FULL_SHARD | SHARD_GRAD_OP | HYBRID_SHARD | NO_SHARD
    # Modules that become FSDP units: whole decoder blocks (backbones/blocks.DecoderBlock, one module call
    # per block, so the unit's hooks fire around it) and the vision layers; everything else is the root unit.
    # Names absent from the model are skipped (the default covers the PaliGemma and Qwen2.5-VL backbones).
    fsdp_wrap: list[str] = field(
        default_factory=lambda: ["DecoderBlock", "SiglipEncoderLayer", "Qwen2_5_VLVisionBlock"])
    fsdp_cpu_offload: bool = False


@dataclass
class TrainConfig:
    preset: str = "custom"  # the train preset this config started from (see presets/train.py)
    name: str | None = None  # run name (default: the config file's stem or the preset)
    policy_preset: str = "tiny"  # a contextvla.config preset: tiny | small | cpu-small | pi0
    policy: dict[str, Any] = field(default_factory=dict)  # overrides of the policy preset's fields
    init_from: str | None = None  # start from these weights: a contextvla checkpoint / pretrained dir
    dataset: DataConfig = field(default_factory=DataConfig)
    output_dir: str | None = None  # the run directory (default: runs/<name>)
    overwrite: bool = False  # allow starting a fresh run in a directory that already has checkpoints
    steps: int = 1000  # optimizer steps
    batch_size: int = 32  # global effective batch per optimizer step (all processes, all micro-batches)
    grad_accum_steps: int = 1
    grad_clip_norm: float | None = 1.0  # None = no clipping (the norm is still logged)
    # a NaN/inf loss or gradient skips that optimizer step (counted in the metrics); this many in a row stop the run
    max_nonfinite_steps: int = 5
    precision: str = "auto"  # auto (bf16 autocast on CUDA when supported, else fp32) | fp32 | bf16
    gradient_checkpointing: bool = False
    device: str = "auto"  # auto | cpu | cuda
    seed: int = 0
    num_threads: int | None = None  # torch CPU threads per process (None = torch's default)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    freeze: FreezeConfig = field(default_factory=FreezeConfig)
    train_expert_only: bool = False  # LeRobot's name: freeze the whole VLM (= freeze.backbone), train the head
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    # Storage dtype of frozen weights: auto = bfloat16 under bf16 precision (normalization layers stay
    # float32), else float32. Trainable weights stay float32 (adapters.cast_for_training).
    frozen_dtype: str = "auto"
    ema: EMAConfig = field(default_factory=EMAConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------------------------------
    def validate(self) -> None:
        def bad(msg: str) -> None:
            raise ConfigError(f"TrainConfig: {msg}")

        if self.steps < 1:
            bad(f"steps={self.steps} must be >= 1")
        if self.batch_size < 1 or self.grad_accum_steps < 1:
            bad(f"batch_size={self.batch_size} and grad_accum_steps={self.grad_accum_steps} must be >= 1")
        if self.batch_size % self.grad_accum_steps:
            bad(f"batch_size={self.batch_size} is not a multiple of grad_accum_steps={self.grad_accum_steps}")
        if self.precision not in PRECISIONS:
            bad(f"precision={self.precision!r} is not one of {PRECISIONS}")
        if self.device not in DEVICES:
            bad(f"device={self.device!r} is not one of {DEVICES}")
        if self.optimizer.name not in OPTIMIZERS:
            bad(f"optimizer.name={self.optimizer.name!r} is not one of {OPTIMIZERS}")
        if self.scheduler.name not in SCHEDULERS:
            bad(f"scheduler.name={self.scheduler.name!r} is not one of {SCHEDULERS}")
        if self.scheduler.warmup_steps < 0:
            bad(f"scheduler.warmup_steps={self.scheduler.warmup_steps} must be >= 0")
        if not 0.0 <= self.scheduler.min_lr_ratio <= 1.0:
            bad(f"scheduler.min_lr_ratio={self.scheduler.min_lr_ratio} must be in [0, 1]")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            bad(f"grad_clip_norm={self.grad_clip_norm} must be > 0 or null")
        if not 0.0 <= self.ema.decay < 1.0 or self.ema.update_every < 1:
            bad(f"ema.decay={self.ema.decay} must be in [0, 1) and ema.update_every >= 1")
        if self.checkpoint.every < 0 or self.checkpoint.keep_last < 0:
            bad("checkpoint.every and checkpoint.keep_last must be >= 0")
        if self.logging.every < 1:
            bad(f"logging.every={self.logging.every} must be >= 1")
        if self.distributed.strategy not in STRATEGIES:
            bad(f"distributed.strategy={self.distributed.strategy!r} is not one of {STRATEGIES}")
        if self.distributed.strategy == "fsdp" and self.ema.enabled:
            bad("ema.enabled with distributed.strategy='fsdp' is not supported (the EMA would need the full weights "
                "on every rank); use ddp or disable the EMA")
        if self.frozen_dtype not in FROZEN_DTYPES:
            bad(f"frozen_dtype={self.frozen_dtype!r} is not one of {FROZEN_DTYPES}")
        if self.frozen_dtype == "bfloat16" and self.precision == "fp32":
            bad("frozen_dtype=bfloat16 needs bf16 autocast (precision=bf16 or auto on a GPU), not precision=fp32")
        if self.lora.enabled:
            parts = self.lora.parts()
            if not parts:
                bad("lora.enabled but both lora.backbone.enabled and lora.expert.enabled are false")
            if "backbone" in parts and (self.train_expert_only or self.freeze.backbone or self.freeze.language_model):
                bad("lora.backbone adapts the VLM that train_expert_only / freeze.backbone / freeze.language_model "
                    "freezes; set lora.backbone.enabled=false or drop the freeze")
            for name, part in parts.items():
                unknown = [t for t in part["target_modules"] if t not in BLOCK_LINEARS]
                if unknown or not part["target_modules"]:
                    bad(f"lora.{name}.target_modules={part['target_modules']}: each must be one of {BLOCK_LINEARS}")
                if part["rank"] < 1 or part["alpha"] <= 0 or not 0.0 <= part["dropout"] < 1.0:
                    bad(f"lora.{name}: rank={part['rank']} must be >= 1, alpha={part['alpha']} > 0, "
                        f"dropout={part['dropout']} in [0, 1)")
        if self.max_nonfinite_steps < 1:
            bad(f"max_nonfinite_steps={self.max_nonfinite_steps} must be >= 1 (1 = stop at the first NaN/inf step)")
        if self.dataset.loader_timeout_s < 0:
            bad(f"dataset.loader_timeout_s={self.dataset.loader_timeout_s} must be >= 0 (0 = no timeout)")
        if self.dataset.num_workers < 0:
            bad(f"dataset.num_workers={self.dataset.num_workers} must be >= 0")
        if len(tuple(self.optimizer.betas)) != 2:
            bad(f"optimizer.betas={self.optimizer.betas} must be two numbers")
        self.optimizer.betas = tuple(float(b) for b in self.optimizer.betas)  # type: ignore[assignment]

    def per_device_batch(self, world_size: int) -> int:
        """Samples per process per micro-batch; raises when the global batch does not split evenly."""
        parts = world_size * self.grad_accum_steps
        if self.batch_size % parts:
            raise ConfigError(f"batch_size={self.batch_size} does not split over {world_size} process(es) x "
                              f"grad_accum_steps={self.grad_accum_steps}; use a multiple of {parts}")
        return self.batch_size // parts

    def policy_config(self, dataset_meta: Any = None):
        """The resolved :class:`contextvla.config.ContextVLAConfig`: the policy preset (or the config of
        the ``init_from`` checkpoint directory), then the features of ``dataset_meta`` (cameras, state /
        action dims and the max widths they need, see :mod:`contextvla.data.features`) for every such
        field the ``policy`` overrides do not name, then the ``policy`` overrides."""
        base, fixed_by = self._policy_base()
        overrides = copy.deepcopy(self.policy)
        merged = {**self._features(base, fixed_by, dataset_meta), **overrides}
        try:
            return base.replace(**merged) if merged else base
        except ValueError as e:
            raise ConfigError(f"policy config (policy_preset={self.policy_preset!r}, policy={self.policy}): {e}") from e

    def dataset_features(self, dataset_meta: Any) -> dict[str, Any]:
        """The policy fields :meth:`policy_config` takes from ``dataset_meta`` (those the user did not set)."""
        base, fixed_by = self._policy_base()
        return self._features(base, fixed_by, dataset_meta)

    def _policy_base(self):
        """(the policy config before overrides and dataset features, what fixes its max widths or None)."""
        from ..config import ContextVLAConfig

        try:
            if self.init_from:
                path = Path(self.init_from) / "config.json"
                if path.is_file():
                    return ContextVLAConfig.from_json(path), f"init_from={self.init_from}"
            return ContextVLAConfig.from_preset(self.policy_preset), None
        except ValueError as e:
            raise ConfigError(f"policy config (policy_preset={self.policy_preset!r}, policy={self.policy}): {e}") from e

    def _features(self, base: Any, fixed_by: str | None, dataset_meta: Any) -> dict[str, Any]:
        from ..data.features import policy_features

        try:
            return policy_features(dataset_meta, base, self.policy, fixed_by=fixed_by)
        except ValueError as e:
            raise ConfigError(f"policy config (policy_preset={self.policy_preset!r}, policy={self.policy}): {e}") from e

    @property
    def run_name(self) -> str:
        return self.name or (self.preset if self.preset != "custom" else "run")

    def run_dir(self) -> Path:
        return Path(self.output_dir) if self.output_dir else Path("runs") / self.run_name

    # ------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["optimizer"]["betas"] = list(d["optimizer"]["betas"])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return build(cls, d)

    def save(self, path: str | Path) -> None:
        path = Path(path)
        text = (json.dumps(self.to_dict(), indent=2) + "\n" if path.suffix == ".json"
                else yaml.safe_dump(self.to_dict(), sort_keys=False))
        path.write_text(text)


# ----------------------------------------------------------------------------------------------
# files, presets and dotted overrides
# ----------------------------------------------------------------------------------------------
def read_config_file(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping, got {type(data).__name__}")
    return data


def parse_override(text: str) -> dict[str, Any]:
    """``"a.b.c=value"`` -> ``{"a": {"b": {"c": value}}}``; the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like dotted.key=value (e.g. optimizer.lr=1e-4)")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r}: bad key {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: value {raw!r} is not valid YAML: {e}") from e
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def resolve_dict(file_dict: dict[str, Any] | None = None, overrides: Sequence[str] | dict[str, Any] = (),
                 preset: str | None = None) -> dict[str, Any]:
    """The merged config dict: defaults <- preset <- file <- overrides."""
    from ..presets import TRAIN_PRESETS, preset_overrides

    file_dict = copy.deepcopy(file_dict or {})
    over: dict[str, Any] = {}
    if isinstance(overrides, dict):
        over = copy.deepcopy(overrides)
    else:
        for text in overrides:
            merge(over, parse_override(text))
    name = over.get("preset") or preset or file_dict.get("preset") or "custom"
    d = TrainConfig.__new__(TrainConfig)  # defaults without validation
    for f in dataclasses.fields(TrainConfig):
        setattr(d, f.name, f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
    base = TrainConfig.to_dict(d)
    if name != "custom":
        if name not in TRAIN_PRESETS:
            raise ConfigError(f"unknown train preset {name!r}; known: {sorted(TRAIN_PRESETS)}")
        merge(base, _nested_policy(preset_overrides(name), f"train preset {name!r}"))
    merge(base, _nested_policy(file_dict, "the config file"))
    merge(base, _nested_policy(over, "the overrides"))
    base["preset"] = name
    return base


def _nested_policy(layer: dict[str, Any], what: str) -> dict[str, Any]:
    """``layer`` with its ``policy`` overrides' flat head keys (``dit_backbone_layers``) in their sub-config
    (``dit.backbone_layers``), so that two layers spelling the same field differently merge into one."""
    policy = layer.get("policy")
    if not isinstance(policy, dict):
        return layer
    try:
        return {**layer, "policy": nest_flat_keys(policy)}
    except ValueError as e:
        raise ConfigError(f"policy ({what}): {e}") from e


def load_config(path: str | Path | None = None, overrides: Sequence[str] | dict[str, Any] = (),
                preset: str | None = None) -> TrainConfig:
    """A validated :class:`TrainConfig` from a YAML/JSON file, a preset and dotted overrides."""
    file_dict = read_config_file(path) if path is not None else {}
    d = resolve_dict(file_dict, overrides, preset)
    if path is not None and not d.get("name"):
        d["name"] = Path(path).stem
    cfg = TrainConfig.from_dict(d)
    cfg.policy_config()  # validate the policy side now, with a clear error
    return cfg
