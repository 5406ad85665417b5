"""Pieces the trainer assembles: the accelerator, the data, freezing, the optimizer and the lr schedule."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import warnings
from typing import Any

import torch
from torch import nn

from .config import TrainConfig
from .errors import TrainError


# ----------------------------------------------------------------------------------------------
# accelerator
# ----------------------------------------------------------------------------------------------
def resolve_precision(precision: str, on_cpu: bool) -> str:
    """"fp32" or "bf16". ``auto`` = bf16 autocast on a CUDA device that supports it, fp32 on CPU."""
    if precision == "auto":
        return "bf16" if (not on_cpu and torch.cuda.is_available() and torch.cuda.is_bf16_supported()) else "fp32"
    if precision == "bf16" and not on_cpu and torch.cuda.is_available() and not torch.cuda.is_bf16_supported():
        raise TrainError("precision=bf16 but this GPU does not support bfloat16; use precision=fp32")
    return precision


def fsdp_plugin(cfg: TrainConfig):
    from accelerate.utils import FullyShardedDataParallelPlugin

    d = cfg.distributed
    return FullyShardedDataParallelPlugin(
        fsdp_version=d.fsdp_version,
        sharding_strategy=d.fsdp_sharding if d.fsdp_version == 1 else None,
        reshard_after_forward=None if d.fsdp_version == 1 else d.fsdp_sharding != "SHARD_GRAD_OP",
        auto_wrap_policy="transformer_based_wrap",
        transformer_cls_names_to_wrap=list(d.fsdp_wrap),
        cpu_offload=d.fsdp_cpu_offload,
        state_dict_type="FULL_STATE_DICT",
        use_orig_params=True,  # frozen and trainable parameters may share a unit
        sync_module_states=False,  # every rank builds identical weights (same seed, same files)
    )


def make_accelerator(cfg: TrainConfig):
    try:
        from accelerate import Accelerator
        from accelerate.utils import DistributedDataParallelKwargs
    except ImportError as e:  # pragma: no cover - accelerate is in the `train` extra
        raise TrainError(f"training needs accelerate (pip install 'contextvla[train]'): {e}") from e
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise TrainError("device=cuda but CUDA is not available (use device=auto or device=cpu)")
    on_cpu = cfg.device == "cpu" or not torch.cuda.is_available()
    precision = resolve_precision(cfg.precision, on_cpu)
    kwargs: dict[str, Any] = dict(
        cpu=on_cpu,
        mixed_precision="bf16" if precision == "bf16" else "no",
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=cfg.distributed.find_unused_parameters)],
    )
    if cfg.distributed.strategy == "fsdp":
        kwargs["fsdp_plugin"] = fsdp_plugin(cfg)
    _allow_new_settings(kwargs["mixed_precision"])
    acc = Accelerator(**kwargs)
    return acc, precision


def _allow_new_settings(mixed_precision: str) -> None:
    """accelerate keeps one AcceleratorState per process and refuses a second Accelerator with other
    settings; several runs in one process (a notebook, `reproduce`, tests) may differ in precision.
    Forget the old state then (the process group, in PartialState, is kept)."""
    from accelerate.state import AcceleratorState

    shared = AcceleratorState._shared_state
    if shared and str(shared.get("_mixed_precision", mixed_precision)) != mixed_precision:
        shared.clear()


# ----------------------------------------------------------------------------------------------
# data: dataset + stats, with the checks that must fail before training starts
# ----------------------------------------------------------------------------------------------
def needed_stats(policy_config: Any) -> dict[str, tuple[str, ...]]:
    from ..normalize import REQUIRED

    return {k: REQUIRED[m] for k, m in policy_config.normalization.items() if REQUIRED.get(m)}


def lacking_stats(stats: dict[str, Any], needs: dict[str, tuple[str, ...]]) -> list[str]:
    return [f"{k}.{n}" for k, names in needs.items() for n in names if n not in stats.get(k, {})]


def open_dataset(cfg: TrainConfig):
    """The run's :class:`~contextvla.data.DatasetMeta`, with the ``dataset.conventions`` overrides declared on
    it, and the notices to print (one line each: what the dataset does not declare)."""
    from ..data import DatasetFormatError, DatasetMeta
    from ..data.conventions import declare, missing_conventions, missing_conventions_warning

    d = cfg.dataset
    if not d.path:
        raise TrainError("dataset.path is not set: give a LeRobot v3.0 dataset directory or hub repo id "
                         "(e.g. `contextvla train --config cfg.yaml dataset.path=data/pnp`)")
    try:
        meta = DatasetMeta(d.path, d.revision)
    except FileNotFoundError as e:
        raise TrainError(f"dataset {d.path!r}: {e}") from e
    except (DatasetFormatError, ValueError, KeyError, OSError) as e:
        from .faults import unreadable_report

        raise TrainError(f"dataset {d.path!r} is not a readable LeRobot v3.0 dataset: {e}"
                         f"{unreadable_report(d.path)}") from e
    try:
        declared = declare(meta, dataclasses.asdict(d.conventions))
    except ValueError as e:
        raise TrainError(f"dataset.conventions: {e}") from e
    missing = missing_conventions(declared)
    return meta, ([missing_conventions_warning(d.path, missing)] if missing else [])


def pretrained_features(policy_config: Any, meta: Any, cfg: TrainConfig) -> dict[str, Any]:
    """The dataset features (:mod:`contextvla.data.features`) for a policy loaded from released weights;
    its max widths are those of the loaded policy (a pi0 checkpoint's projections fix them)."""
    from ..data.features import policy_features

    kind, _ = pretrained_spec(cfg.init_from or "")  # type: ignore[misc]
    hint = ("set policy.max_state_dim / policy.max_action_dim to build a wider action expert (it is freshly "
            "initialized from a PaliGemma checkpoint)") if kind == "paligemma" else None
    try:
        return policy_features(meta, policy_config, cfg.policy, fixed_by=f"init_from={cfg.init_from}", hint=hint)
    except ValueError as e:
        raise TrainError(str(e)) from e


def build_dataset(cfg: TrainConfig, policy_config: Any, stats_override: dict | None = None, meta: Any = None,
                  episodes: list[int] | None = None):
    """(MultiFrameDataset, stats) for the run; every dataset/policy disagreement raises TrainError.
    ``meta``: the dataset's metadata from :func:`open_dataset` (opened here when None); ``episodes``:
    the episodes to train on (default ``dataset.episodes``; :func:`.faults.verify_for_run` drops bad ones)."""
    from ..data import DatasetFormatError, MultiFrameDataset
    from ..data.stats import compute_stats, to_jsonable
    from ..normalize import load_stats

    d = cfg.dataset
    if meta is None:
        meta, _ = open_dataset(cfg)
    stats: dict[str, Any] = dict(meta.stats)
    if stats_override is not None:
        stats.update(stats_override)
    elif d.stats_path:
        try:
            stats.update(load_stats(d.stats_path))
        except (OSError, ValueError) as e:
            raise TrainError(f"dataset.stats_path={d.stats_path!r}: {e}") from e
    # features the dataset lacks altogether are reported by check_compatible below
    needs = {k: v for k, v in needed_stats(policy_config).items() if k in meta.features}
    if lacking_stats(stats, needs) and d.compute_stats:
        stats.update(to_jsonable(compute_stats(meta.root, write=False)))
    lacking = lacking_stats(stats, needs)
    if lacking:
        raise TrainError(f"normalization stats lack {lacking} (policy normalization {policy_config.normalization}); "
                         f"set dataset.compute_stats=true, give dataset.stats_path, or use 'identity' for that feature")
    meta.stats = stats  # the check below and the dataset see the stats actually used
    try:
        ds = MultiFrameDataset.for_policy(meta.root, policy_config, resize_images=d.resize_images,
                                          episodes=episodes if episodes is not None else d.episodes, meta=meta,
                                          cache_frames=d.cache_frames)
    except (ValueError, FileNotFoundError, DatasetFormatError) as e:
        raise TrainError(str(e)) from e
    return ds, stats


PRETRAINED_PREFIXES = ("pi0:", "paligemma:")


def pretrained_spec(init_from: str) -> tuple[str, str] | None:
    """``"pi0:lerobot/pi0_base"`` -> ("pi0", "lerobot/pi0_base"); None for a contextvla checkpoint dir."""
    for prefix in PRETRAINED_PREFIXES:
        if init_from.startswith(prefix):
            return prefix[:-1], init_from[len(prefix):]
    return None


def load_pretrained_spec(init_from: str, cfg: TrainConfig, dtype: str | None = "float32"):
    """A policy with released weights (fp32 for training, or ``dtype=None``: as stored, when
    :func:`prepare_for_training` casts them next; bf16 autocast comes from ``precision``):
    ``pi0:<dir or repo id>`` (LeRobot / openpi pi0) or ``paligemma:<dir or repo id>`` (backbone only).
    The train config's ``policy`` overrides apply (mode, num_frames, cameras, dims, ...)."""
    from ..weights.pi0 import load_paligemma, load_pi0

    kind, source = pretrained_spec(init_from)  # type: ignore[misc]
    loader = load_pi0 if kind == "pi0" else load_paligemma
    try:
        return loader(source, dtype=dtype, preset=cfg.policy_preset, **copy.deepcopy(cfg.policy))
    except (OSError, ValueError) as e:
        raise TrainError(f"init_from={init_from!r}: {e}") from e


def adopt_dataset_conventions(policy_config: Any, dataset: Any) -> Any:
    """The policy config with the dataset's declared conventions (image orientation, gripper sign,
    action space, fps) filled in where the policy declares none, so the checkpoint carries them and
    evaluation / serving can check them. Conflicts were already refused by ``check_compatible``."""
    meta = getattr(dataset, "meta", None)
    if meta is None:
        return policy_config
    declared = dict(getattr(meta, "conventions", {}) or {})
    if getattr(meta, "fps", None) is not None:
        declared.setdefault("fps", meta.fps)
    current = policy_config.conventions
    fill = {k: declared[k] for k in ("image_orientation", "gripper", "action_space", "fps")
            if getattr(current, k) is None and declared.get(k) is not None}
    return policy_config.replace(conventions=fill) if fill else policy_config


# ----------------------------------------------------------------------------------------------
# freezing, optimizer, schedule
# ----------------------------------------------------------------------------------------------
FREEZE_GROUPS = {  # parameter names of the PaliGemma and Qwen2.5-VL backbones
    "vision_tower": r"^backbone\.vlm\.model\.(vision_tower\.|visual\.(?!merger\.))",
    "projector": r"^backbone\.vlm\.model\.(multi_modal_projector\.|visual\.merger\.)",
    "language_model": r"^backbone\.vlm\.(model\.language_model\.|lm_head\.)",
    "backbone": r"^backbone\.",
}


def apply_freeze(policy: nn.Module, cfg: TrainConfig) -> dict[str, int]:
    """Set requires_grad=False on the configured groups; returns parameters frozen per group."""
    patterns = {g: p for g, p in FREEZE_GROUPS.items()
                if getattr(cfg.freeze, g) or (g == "backbone" and cfg.train_expert_only)}
    patterns.update({f"pattern:{p}": p for p in cfg.freeze.patterns})
    counts = {}
    for group, pattern in patterns.items():
        rx = re.compile(pattern)
        n = 0
        for name, p in policy.named_parameters():
            if rx.search(name):
                p.requires_grad_(False)
                n += p.numel()
        if n == 0:
            warnings.warn(f"freeze {group}: no parameter matched {pattern!r}")
        counts[group] = n
    return counts


def resolve_frozen_dtype(frozen_dtype: str, precision: str) -> str:
    """"bfloat16" or "float32": ``auto`` follows the precision (bf16 autocast -> bf16 frozen weights)."""
    if frozen_dtype == "auto":
        return "bfloat16" if precision == "bf16" else "float32"
    if frozen_dtype == "bfloat16" and precision != "bf16":
        raise TrainError(f"frozen_dtype=bfloat16 needs bf16 autocast, but the run's precision is {precision} "
                         "(precision=auto is fp32 on a CPU); set precision=bf16 or frozen_dtype=float32")
    return frozen_dtype


def set_gradient_checkpointing(policy: nn.Module, enabled: bool) -> None:
    """Recompute the backbone, expert and vision blocks in the backward pass."""
    policy.gradient_checkpointing = bool(enabled)  # context.py's blocks and the head's suffix layers
    vlm = policy.backbone.vlm  # the Hugging Face model (VLMBackbone.vlm); the probes below are on its API
    # the vision encoder runs through its Hugging Face forward, which checkpoints its layers
    new = hasattr(vlm, "activation_checkpointing_enable")  # transformers >= 5.x
    if enabled:
        if new:
            vlm.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
        elif hasattr(vlm, "gradient_checkpointing_enable"):
            vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        # Hugging Face also hooks every input embedding (SigLIP's patch embedding included) to make
        # its output require grad, which reentrant checkpointing needs and ours (non-reentrant) does
        # not: left on, a frozen vision tower (expert-only, lora-frozen-vision) is recomputed and
        # back-propagated through for nothing.
        if hasattr(vlm, "disable_input_require_grads"):
            vlm.disable_input_require_grads()
    elif getattr(vlm, "is_activation_checkpointing" if new else "is_gradient_checkpointing", False):
        vlm.activation_checkpointing_disable() if new else vlm.gradient_checkpointing_disable()


def prepare_for_training(policy: nn.Module, cfg: TrainConfig, precision: str) -> dict[str, Any]:
    """What the trainer (and ``bench train``) does to a built policy, in order: gradient
    checkpointing, LoRA adapters (unless the policy already carries them: a resumed run), the
    freeze groups, then the storage dtypes (trainable float32, frozen ``frozen_dtype``)."""
    from ..adapters import AdapterError, add_lora, cast_for_training, has_lora

    set_gradient_checkpointing(policy, cfg.gradient_checkpointing)
    lora: dict[str, int] = {}
    if cfg.lora.enabled and not has_lora(policy):
        try:
            lora = add_lora(policy, cfg.lora.parts())
        except AdapterError as e:
            raise TrainError(str(e)) from e
    frozen = apply_freeze(policy, cfg)
    frozen_dtype = resolve_frozen_dtype(cfg.frozen_dtype, precision)
    bytes_by_dtype = cast_for_training(policy, frozen_dtype)
    return {"lora": lora, "frozen": frozen, "frozen_dtype": frozen_dtype, "weight_bytes": bytes_by_dtype}


def fsdp_units_present(policy: nn.Module, names: list[str]) -> list[str]:
    """The configured FSDP unit class names that exist in this policy (accelerate rejects absent ones;
    the default list covers several backbone families)."""
    present = {type(m).__name__ for m in policy.modules()}
    units = [n for n in names if n in present]
    cfg = getattr(policy, "config", None)
    if cfg is not None and cfg.uses_memory and "SiglipEncoderLayer" in units:
        # mode="mem" runs a space-time layer through the layer's norms and projections (backbones/siglip_memory.py),
        # not its forward, so an FSDP unit around the whole layer would not gather its norms for it
        raise TrainError("mode='mem' with distributed.strategy='fsdp': remove SiglipEncoderLayer from "
                         "distributed.fsdp_wrap (its Linear layers stay units of their own), or use ddp")
    return units


def make_optimizer(policy: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    o = cfg.optimizer
    named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
    if not named:
        raise TrainError("every parameter is frozen: nothing to train (check the freeze settings)")
    if o.decay_norms_and_biases:
        groups = [{"params": [p for _, p in named], "weight_decay": o.weight_decay}]
    else:
        groups = [{"params": [p for _, p in named if p.ndim >= 2], "weight_decay": o.weight_decay},
                  {"params": [p for _, p in named if p.ndim < 2], "weight_decay": 0.0}]
        groups = [g for g in groups if g["params"]]
    return torch.optim.AdamW(groups, lr=o.lr, betas=tuple(o.betas), eps=o.eps, weight_decay=o.weight_decay)


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of the peak lr for optimizer step ``step`` (0-based): linear warmup from
    1/(warmup+1) to 1 (as openpi), then cosine / linear decay to ``min_lr_ratio`` or constant."""
    s = cfg.scheduler
    if step < s.warmup_steps:
        return (step + 1) / (s.warmup_steps + 1)
    if s.name == "constant":
        return 1.0
    total = s.decay_steps if s.decay_steps is not None else cfg.steps
    progress = min(1.0, (step - s.warmup_steps) / max(1, total - s.warmup_steps))
    shape = 0.5 * (1.0 + math.cos(math.pi * progress)) if s.name == "cosine" else 1.0 - progress
    return s.min_lr_ratio + (1.0 - s.min_lr_ratio) * shape


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, cfg))


def count_parameters(policy: nn.Module) -> dict[str, int]:
    total = sum(p.numel() for p in policy.parameters())
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    return {"total": total, "trainable": trainable, "frozen": total - trainable}
