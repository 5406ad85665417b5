"""``Trainer.setup``: everything that can fail on bad input fails here, before the first step.

The setup is a sequence of named steps (:meth:`TrainerSetup.setup` lists them in order), each
setting the trainer attributes the later ones and the loop read:

1. ``_setup_processes``: the accelerator, this process's rank, FSDP or not, the per-device batch;
2. ``_setup_run_dir``: the checkpoint to resume from (damaged ones set aside), the run directory;
3. ``_resolve_policy_config``: the policy config (the resumed run's, a released checkpoint's or the
   train config's), with the features the dataset fixes;
4. ``_setup_data``: the dataset (checked by ``dataset verify`` first), its stats, the sampler;
5. ``_build_policy``: the policy (fresh, released weights, ``init_from`` or the resumed checkpoint);
6. ``_prepare_policy``: freezing / LoRA / dtypes, parameter counts, EMA;
7. ``_distribute``: FSDP sharding or accelerate's wrapping, the optimizer and the lr schedule;
8. ``_restore``: the resumed checkpoint's step, data position, optimizer, scheduler, EMA and RNG.

Mixed into :class:`~.loop.Trainer` (which holds the loop); kept apart so that both stay readable.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data.features import describe as describe_features
from . import checkpoint as ckpt_io
from . import faults
from .config import ConfigError
from .data import ShardedBatchSampler, mix_seed
from .ema import EMA
from .errors import TrainError
from .setup import (
    adopt_dataset_conventions,
    build_dataset,
    count_parameters,
    fsdp_units_present,
    lacking_stats,
    load_pretrained_spec,
    make_accelerator,
    make_optimizer,
    make_scheduler,
    needed_stats,
    open_dataset,
    prepare_for_training,
    pretrained_features,
    pretrained_spec,
    resolve_frozen_dtype,
)

FINAL_DIR = "final"
BASE_DIR = "base"  # LoRA runs without an external base: the frozen weights the adapters refer to


def _same_stats(a: dict, b: dict) -> bool:
    """Equal as the policy uses them (float32; the policy saves float32-rounded values)."""
    for key, entry in b.items():
        for name, value in entry.items():
            other = a.get(key, {}).get(name)
            if other is None or not np.array_equal(np.asarray(other, np.float32), np.asarray(value, np.float32)):
                return False
    return True


class TrainerSetup:
    """The setup steps of :class:`~.loop.Trainer` (which sets ``cfg``, ``resume``, ``_dataset_arg``,
    ``_stats_arg``, ``notices`` and ``_ready`` in its ``__init__``)."""

    def setup(self):
        if self._ready:
            return self
        self._setup_processes()
        resume_from = self._setup_run_dir()
        meta, pretrained = self._resolve_policy_config(resume_from)
        stats = self._setup_data(meta, resume_from)
        policy, lora_resume = self._build_policy(resume_from, pretrained, stats)
        self._prepare_policy(policy, resume_from, lora_resume)
        self._distribute(policy)
        self.start_step, self.data_position = 0, 0
        if resume_from is not None:
            self._restore(resume_from)
        self.resumed_from = resume_from
        self._ready = True
        return self

    # ------------------------------------------------------------------------------------------
    def _setup_processes(self) -> None:
        cfg = self.cfg
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        self.accelerator, self.precision = make_accelerator(cfg)
        acc = self.accelerator
        self.rank, self.world_size, self.is_main = acc.process_index, acc.num_processes, acc.is_main_process
        self.fsdp = acc.distributed_type.name == "FSDP"
        # accelerate shards on GPUs only; on CPU processes the trainer applies FSDP2 itself (train/fsdp.py)
        self.own_fsdp = cfg.distributed.strategy == "fsdp" and not self.fsdp and self.world_size > 1
        self.fsdp = self.fsdp or self.own_fsdp
        self.shards: dict[str, Any] | None = None
        try:
            self.per_device_batch = cfg.per_device_batch(self.world_size)
        except ValueError as e:
            raise TrainError(str(e)) from e

    def _setup_run_dir(self) -> Path | None:
        """The checkpoint to resume from (None: a fresh run); the run directory made ready on rank 0."""
        cfg, acc = self.cfg, self.accelerator
        self.run_dir = cfg.run_dir()
        try:  # every rank picks the same checkpoint (the newest whose checksums hold); rank 0 moves damaged ones aside
            resume_from, notes, damaged = ckpt_io.select_resume(self.resume, self.run_dir)
        except (FileNotFoundError, ValueError) as e:
            raise TrainError(str(e)) from e
        if self.is_main:
            for note in notes:
                warnings.warn(note)
        if self.resume is True and resume_from is None and self.is_main:
            warnings.warn(f"--resume: {self.run_dir} has no checkpoint yet; starting from step 0")
        if resume_from is None and ckpt_io.list_checkpoints(self.run_dir) and not cfg.overwrite:
            raise TrainError(f"{self.run_dir} already has checkpoints; pass --resume to continue that run, "
                             "overwrite=true to start it over, or choose another output_dir")
        acc.wait_for_everyone()
        if self.is_main:
            ckpt_io.set_aside(damaged)
        if self.is_main:
            if resume_from is None and cfg.overwrite:
                for sub in (ckpt_io.CHECKPOINTS_DIR, FINAL_DIR, BASE_DIR, "tensorboard", "rank_logs"):
                    shutil.rmtree(self.run_dir / sub, ignore_errors=True)
            self.run_dir.mkdir(parents=True, exist_ok=True)
            ckpt_io.clean_stale(self.run_dir)
        acc.wait_for_everyone()
        return resume_from

    def _resolve_policy_config(self, resume_from: Path | None):
        """(the dataset's metadata or None, a policy built from released weights or None); sets ``policy_config``.

        Cameras and state / action dims come from the dataset unless ``policy.*`` sets them (data/features.py)."""
        cfg = self.cfg
        meta, self.notices = open_dataset(cfg) if self._dataset_arg is None else (None, [])
        taken: dict[str, Any] = {}
        pretrained = None  # a policy built from released weights (init_from="pi0:..." / "paligemma:...")
        if resume_from is not None and (resume_from / "config.json").is_file():
            from ..config import ContextVLAConfig

            self.policy_config = ContextVLAConfig.from_json(resume_from / "config.json")  # what the run trained
        elif cfg.init_from and pretrained_spec(cfg.init_from) is not None:
            low = resolve_frozen_dtype(cfg.frozen_dtype, self.precision) == "bfloat16"
            pretrained = load_pretrained_spec(cfg.init_from, cfg, dtype=None if low else "float32")  # cast below
            taken = pretrained_features(pretrained.config, meta, cfg) if meta is not None else {}
            self.policy_config = pretrained.config.replace(**taken) if taken else pretrained.config
        else:
            try:
                self.policy_config = cfg.policy_config(meta)
                taken = cfg.dataset_features(meta) if meta is not None else {}
            except ConfigError as e:
                raise TrainError(str(e)) from e
        if taken:
            self.notices.insert(0, f"policy features from the dataset: {describe_features(taken)} "
                                   "(set policy.<field> to override)")
        return meta, pretrained

    def _setup_data(self, meta: Any, resume_from: Path | None) -> dict | None:
        """The dataset, the sampler and the normalization stats (returned) the run trains with."""
        cfg = self.cfg
        if self._dataset_arg is not None:
            self.dataset, stats = self._dataset_arg, self._stats_arg
            if stats is None:
                stats = getattr(self._dataset_arg, "stats", None)
        else:
            episodes, notes = faults.verify_for_run(cfg, meta, self.policy_config)  # cheap check, model not built yet
            self.notices += notes
            self.dataset, stats = build_dataset(cfg, self.policy_config, self._stats_arg, meta, episodes=episodes)
        self.policy_config = adopt_dataset_conventions(self.policy_config, self.dataset)
        if resume_from is not None and (resume_from / "stats.json").is_file():
            saved = json.loads((resume_from / "stats.json").read_text())  # the stats the run trained with
            if stats is not None and not _same_stats(stats, saved) and self.is_main:
                warnings.warn(f"resuming with the normalization stats saved in {resume_from}; they differ from "
                              "the dataset's current stats")
            stats = {**(stats or {}), **saved}
        lacking = lacking_stats(stats or {}, needed_stats(self.policy_config))
        if lacking:
            raise TrainError(f"normalization stats lack {lacking} (policy normalization "
                             f"{self.policy_config.normalization}); pass stats or use 'identity' for that feature")
        try:
            self.sampler = ShardedBatchSampler(len(self.dataset), self.per_device_batch, self.world_size, self.rank,
                                               seed=cfg.seed, shuffle=cfg.dataset.shuffle)
        except ValueError as e:
            raise TrainError(str(e)) from e
        return stats

    def _build_policy(self, resume_from: Path | None, pretrained: Any, stats: dict | None):
        """(the policy with its starting weights, whether it is a LoRA checkpoint being resumed)."""
        from .. import adapters
        from ..policy import ContextVLAPolicy

        cfg = self.cfg
        torch.manual_seed(mix_seed(cfg.seed, 0x1417))  # same initialization on every rank
        lora_resume = resume_from is not None and adapters.is_adapter_dir(resume_from)
        try:
            if lora_resume:  # the base rebuilt from its reference and checked, the trained tensors loaded
                policy = self._load_lora_checkpoint(resume_from)
            elif pretrained is not None:
                policy = pretrained
                policy.config = self.policy_config  # the same config plus the dataset's conventions (metadata)
                if stats:
                    policy.set_stats(stats)  # normalize with the fine-tuning dataset's statistics
            else:
                policy = ContextVLAPolicy(self.policy_config, stats,
                                          load_backbone_weights=not (cfg.init_from or resume_from))
        except (ValueError, OSError) as e:
            raise TrainError(f"cannot build the policy: {e}") from e
        if cfg.init_from and resume_from is None and pretrained is None:
            try:
                ckpt_io.load_weights(policy, Path(cfg.init_from))
            except (OSError, RuntimeError) as e:
                raise TrainError(f"init_from={cfg.init_from!r}: cannot load its weights into this policy: {e}") from e
        if resume_from is not None and not lora_resume:
            if cfg.lora.enabled:
                raise TrainError(f"lora.enabled, but {resume_from} is a full checkpoint (no adapter_config.json): "
                                 "it was trained without LoRA")
            ckpt_io.load_weights(policy, resume_from)
        return policy, lora_resume

    def _prepare_policy(self, policy: Any, resume_from: Path | None, lora_resume: bool) -> None:
        """Freezing, LoRA adapters and storage dtypes; the parameter counts, tied weights and the EMA."""
        from .. import adapters

        cfg = self.cfg
        prepared = prepare_for_training(policy, cfg, self.precision)
        self.frozen, self.lora_params = prepared["frozen"], prepared["lora"]
        self.adapter_meta = None
        if cfg.lora.enabled:
            self.adapter_meta = (adapters.read_meta(resume_from) if lora_resume
                                 else self._new_adapter_meta(policy, prepared["frozen_dtype"]))
        self.param_counts = count_parameters(policy)
        self.tied = frozenset(ckpt_io.tied_duplicates(policy))
        self.ema = EMA(policy, cfg.ema.decay, cfg.ema.warmup) if cfg.ema.enabled else None

    def _distribute(self, policy: Any) -> None:
        """FSDP units (sharded by the trainer on CPU processes, by accelerate on GPUs) or DDP; the optimizer
        (after sharding: it must hold the sharded parameters) and the lr schedule."""
        cfg, acc = self.cfg, self.accelerator
        units = fsdp_units_present(policy, cfg.distributed.fsdp_wrap) if self.fsdp else []
        if self.own_fsdp:
            from . import fsdp

            self.shards = fsdp.shard(policy, units)  # before the optimizer: it must hold the sharded parameters
            self.model, self.policy = policy, policy
            self.optimizer = acc.prepare_optimizer(make_optimizer(policy, cfg))
        else:
            optimizer = make_optimizer(policy, cfg)
            if self.fsdp:
                acc.state.fsdp_plugin.transformer_cls_names_to_wrap = units
            self.model, self.optimizer = acc.prepare(policy, optimizer)
            self.policy = acc.unwrap_model(self.model)
        if self.ema is not None:
            self.ema.shadow = {k: v.to(acc.device) for k, v in self.ema.shadow.items()}
        self.scheduler = make_scheduler(self.optimizer.optimizer, cfg)

    # ------------------------------------------------------------------------------------------
    # LoRA: adapter checkpoints refer to a base; a run without an external one keeps its own
    # ------------------------------------------------------------------------------------------
    def _load_lora_checkpoint(self, ckpt: Path):
        from .. import adapters

        if not self.cfg.lora.enabled:
            raise TrainError(f"{ckpt} is a LoRA adapter checkpoint but lora.enabled is false in this config")
        saved = adapters.read_meta(ckpt)["lora"]
        if saved != self.cfg.lora.parts():
            raise TrainError(f"lora settings {self.cfg.lora.parts()} differ from those {ckpt} was trained with {saved}")
        policy = adapters.load_adapter_dir(ckpt, for_training=True)
        policy.config = self.policy_config
        return policy

    def _new_adapter_meta(self, policy, frozen_dtype: str) -> dict[str, Any]:
        """The base reference of a fresh LoRA run: the released pi0 checkpoint or contextvla
        directory it starts from, else ``<run>/base`` (written now: random or PaliGemma-only starts
        cannot be rebuilt from a name); with the digest of the frozen weights."""
        from .. import adapters

        cfg = self.cfg
        spec = pretrained_spec(cfg.init_from) if cfg.init_from else None
        if spec is not None and spec[0] == "pi0":
            base = {"kind": "pi0", "source": spec[1]}
        elif cfg.init_from and spec is None:
            base = {"kind": "dir", "source": str(Path(cfg.init_from).resolve())}
        else:
            base = {"kind": "dir", "source": str((self.run_dir / BASE_DIR).resolve())}
            if self.is_main:
                tmp = self.run_dir / f".tmp-{BASE_DIR}"
                shutil.rmtree(tmp, ignore_errors=True)
                adapters.save_base_dir(policy, tmp)
                shutil.rmtree(self.run_dir / BASE_DIR, ignore_errors=True)
                os.rename(tmp, self.run_dir / BASE_DIR)
            self.accelerator.wait_for_everyone()
        trained = {n for n, p in policy.named_parameters() if p.requires_grad}
        base["digest"] = adapters.base_digest(policy, trained)
        return adapters.adapter_meta(cfg.lora.parts(), base, frozen_dtype)

    def _restore(self, ckpt: Path) -> None:
        cfg = self.cfg
        state = ckpt_io.load_training_state(ckpt)
        self.start_step = int(state["step"])
        saved_global = int(state["per_device_batch"]) * int(state["world_size"])
        new_global = self.per_device_batch * self.world_size
        self.data_position = int(state["data_position"])
        if saved_global != new_global:  # keep the number of samples seen; the order changes at the seams
            if self.is_main:
                warnings.warn(f"resuming with {new_global} samples per micro-batch instead of {saved_global}: "
                              "the run continues but is not an exact continuation")
            self.data_position = self.data_position * saved_global // new_global
        if int(state.get("batch_size", cfg.batch_size)) != cfg.batch_size and self.is_main:
            warnings.warn(f"batch_size changed from {state['batch_size']} to {cfg.batch_size} on resume")
        if self.own_fsdp:
            from . import fsdp

            fsdp.load_local_optimizer_state(self.optimizer.optimizer, ckpt_io.load_optimizer_shard(ckpt, self.rank))
        elif self.fsdp:
            self.optimizer.optimizer.load_state_dict(ckpt_io.load_optimizer_shard(ckpt, self.rank))
        else:
            self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.ema is not None:
            ema_state = ckpt_io.load_ema(ckpt)
            if ema_state is None:
                warnings.warn(f"{ckpt} has no EMA weights; the EMA restarts from the current weights")
            else:
                self.ema.load_state_dict({k: v.to(self.accelerator.device) for k, v in ema_state.items()},
                                         state.get("ema_num_updates", 0))
        rng = ckpt_io.load_rng(ckpt, self.rank)
        if rng is not None:
            ckpt_io.set_rng_state(rng)
