"""The Trainer: one loop from 1 CPU process to many GPUs (accelerate: DDP, or FSDP for pi0 size).

One optimizer step = ``grad_accum_steps`` micro-batches on each of ``world_size`` processes;
``batch_size`` is the global total (see :mod:`.config`). Determinism: the data order is a pure
function of (seed, epoch) (:mod:`.data`), and before every micro-batch the python / numpy / torch
RNGs are re-seeded from (seed, step, micro-batch, rank), so the flow-matching noise and time and any
dropout of a step do not depend on what ran before. With the weights, optimizer, scheduler and
data position restored from a checkpoint, a resumed run repeats the uninterrupted one bit for bit
(on the same hardware and software; ``tests/test_train_resume.py`` checks it on CPU).

Failure behavior (``docs/reliability.md``): bad configs, dataset/policy disagreements and a dataset
that fails the cheap ``dataset verify`` check raise :class:`TrainError` in :meth:`Trainer.setup`
(its steps: :mod:`.trainer_setup`), before the model is built. A NaN/inf loss or gradient is
detected on all ranks before the optimizer step, which is then skipped and counted;
``max_nonfinite_steps`` in a row raise :class:`NonFiniteLossError` naming the step and the offending
batches (:mod:`.faults`). Weights are checked finite before every save, so no checkpoint holds a
corrupted model. A batch that cannot be loaded raises :class:`DataLoadError` naming its samples; a
checkpoint that cannot be written (full disk) raises :class:`CheckpointWriteError` and leaves the
previous one intact; ``--resume`` skips damaged checkpoints (checksums in each checkpoint's
manifest) and says so.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import random
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from . import checkpoint as ckpt_io
from . import faults
from .config import TrainConfig
from .data import BatchStream, mix_seed
from .errors import CheckpointWriteError, DataLoadError, NonFiniteLossError
from .logging import TrainLogger
from .trainer_setup import FINAL_DIR, TrainerSetup


@dataclass
class TrainResult:
    run_dir: str
    step: int  # optimizer steps completed
    loss: float | None  # loss of the last step run (mean over ranks and micro-batches)
    final_dir: str | None  # the saved policy (EMA weights if enabled), when the run reached `steps`
    last_checkpoint: str | None
    seconds: float
    world_size: int
    ranks_agree: bool | None  # DDP: all ranks ended with identical weights (None: not checked)
    nonfinite_steps: int = 0  # optimizer steps skipped for a NaN/inf loss or gradient

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def weights_digest(module: torch.nn.Module) -> str:
    """sha256 over every parameter's bytes, in name order (identical weights <=> identical digest)."""
    h = hashlib.sha256()
    for name, p in sorted(module.named_parameters()):
        h.update(name.encode())
        h.update(p.detach().to("cpu").contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class Trainer(TrainerSetup):
    """``Trainer(config, resume=False).train()``; ``resume``: True (latest checkpoint of the run
    directory), a checkpoint directory, or a run directory. ``dataset`` / ``stats`` replace the
    configured dataset (any torch Dataset yielding the keys of docs/CONTRACTS.md)."""

    def __init__(self, config: TrainConfig, *, resume: bool | str | Path = False, dataset: Dataset | None = None,
                 stats: dict | None = None):
        # the run's name and directory are made explicit, so the saved config resumes the same run
        self.cfg = dataclasses.replace(config, name=config.run_name, output_dir=str(config.run_dir()))
        self.resume = resume
        self._dataset_arg, self._stats_arg = dataset, stats
        self._ready = False
        self.notices: list[str] = []  # one-line notes printed when training starts (dataset features, conventions)
        self.policy = None
        self.last_loss: float | None = None
        self.last_checkpoint: Path | None = None

    # ------------------------------------------------------------------------------------------
    # one optimizer step
    # ------------------------------------------------------------------------------------------
    def _seed(self, step: int, micro: int) -> None:
        s = mix_seed(self.cfg.seed, step, micro, self.rank)
        random.seed(s)
        np.random.seed(s % (2 ** 32))
        torch.manual_seed(s)

    def _no_sync(self, sync: bool):
        """Gradient accumulation: no gradient reduction on the micro-batches before the last."""
        if sync:
            return nullcontext()
        if self.own_fsdp:
            from . import fsdp

            return fsdp.gradient_sync(self.model, False)
        return self.accelerator.no_sync(self.model)

    def _state_dict(self) -> dict[str, torch.Tensor] | None:
        """The full model state under FSDP (a collective: every rank calls it), else None."""
        if self.own_fsdp:
            from . import fsdp

            return fsdp.full_state_dict(self.model)
        return self.accelerator.get_state_dict(self.model) if self.fsdp else None

    def _optimizer_shard(self) -> dict[str, Any] | None:
        if self.own_fsdp:
            from . import fsdp

            return fsdp.local_optimizer_state(self.optimizer.optimizer)
        return self.optimizer.state_dict() if self.fsdp else None

    def train_step(self, step: int, next_batch: Callable[[], dict[str, Any]]) -> dict[str, float]:
        """Run optimizer step ``step + 1`` (``step`` steps are done) on ``grad_accum_steps`` batches
        from ``next_batch``; returns its metrics. A NaN/inf loss or gradient norm (on any rank) skips
        the update: no optimizer or EMA step (the lr schedule moves on), ``metrics["skipped"]`` = 1 and
        ``metrics["nonfinite"]`` describes it (see :class:`.faults.NonFiniteSteps`)."""
        cfg, acc = self.cfg, self.accelerator
        accum = cfg.grad_accum_steps
        self.model.train()
        loss_sum = torch.zeros((), device=acc.device)
        bad = torch.zeros((), device=acc.device)
        data_time = 0.0
        values, where = [], []
        for micro in range(accum):
            t0 = time.perf_counter()
            batch = next_batch()
            data_time += time.perf_counter() - t0
            where.append({"micro": micro, **faults.batch_where(batch)})
            self._seed(step, micro)
            sync = micro == accum - 1 or self.world_size == 1
            with self._no_sync(sync), acc.autocast() if self.own_fsdp else nullcontext():
                loss, _ = self.model(batch)
                value = loss.detach().float()
                values.append(value)
                bad += (~torch.isfinite(value)).float()
                loss_sum += torch.nan_to_num(value, nan=0.0, posinf=0.0, neginf=0.0)
                acc.backward(loss / accum)
        reduced = torch.stack([loss_sum / accum, bad])
        if self.world_size > 1:
            reduced = acc.reduce(reduced, reduction="sum")
        mean_loss = float(reduced[0]) / self.world_size
        reason = None
        if float(reduced[1]) > 0:
            reason = "the loss is NaN/inf"
            grad_norm = float("nan")
        else:
            max_norm = cfg.grad_clip_norm if cfg.grad_clip_norm is not None else float("inf")
            norm = acc.clip_grad_norm_(self.model.parameters(), max_norm)
            grad_norm = float(norm.full_tensor() if hasattr(norm, "full_tensor") else norm)  # FSDP2: a DTensor
            if not np.isfinite(grad_norm):
                reason = f"the gradient norm is {grad_norm}"
        lr = self.optimizer.param_groups[0]["lr"]
        metrics = {"loss": mean_loss, "lr": lr, "grad_norm": grad_norm, "data_time": data_time, "skipped": 0.0}
        if reason is not None:  # no update; the gradients are dropped
            self.optimizer.zero_grad(set_to_none=True)
            with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": intended here
                warnings.simplefilter("ignore", UserWarning)
                self.scheduler.step()
            losses = [float(v) for v in values]
            for w, v in zip(where, losses):
                w["loss"] = v
            offending = [w for w in where if not np.isfinite(w["loss"])] or where
            metrics.update(loss=float("nan") if float(reduced[1]) > 0 else mean_loss, skipped=1.0,
                           nonfinite={"reason": reason, "grad_norm": grad_norm, "nonfinite_micro_batches":
                                      int(reduced[1]), "micro_batches": offending})
            return metrics
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None and (step + 1) % cfg.ema.update_every == 0:
            self.ema.update(self.policy)
        self.last_loss = mean_loss
        return metrics

    # ------------------------------------------------------------------------------------------
    # the loop
    # ------------------------------------------------------------------------------------------
    def train(self, until_step: int | None = None) -> TrainResult:
        """Train to ``config.steps`` (or stop after step ``until_step``, saving a checkpoint there)."""
        self.setup()
        cfg, acc = self.cfg, self.accelerator
        end = cfg.steps if until_step is None else min(cfg.steps, int(until_step))
        step = self.start_step
        t_start = time.perf_counter()
        if self.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            cfg.save(self.run_dir / ckpt_io.CONFIG_NAME)
            self.policy_config.to_json(self.run_dir / "policy_config.json")
        logger = TrainLogger(self.run_dir, cfg, is_main=self.is_main, total_steps=cfg.steps, start_step=step,
                             resumed=self.resumed_from is not None)
        logger.message(self._summary())
        for notice in self.notices:
            logger.message(f"contextvla train: {notice}")
        stream = BatchStream(self.dataset, self.sampler, num_workers=cfg.dataset.num_workers,
                             pin_memory=bool(cfg.dataset.pin_memory if cfg.dataset.pin_memory is not None
                                             else acc.device.type == "cuda"),
                             prefetch_factor=cfg.dataset.prefetch_factor, start=self.data_position,
                             timeout=cfg.dataset.loader_timeout_s)
        rank_log = self._open_rank_log()
        saved_at = self.start_step if self.resumed_from is not None else -1

        def next_batch() -> dict[str, Any]:
            position = stream.position
            try:
                batch = next(stream)
            except Exception as e:  # name the step, the batch and its samples instead of a bare traceback
                raise faults.data_load_error(e, step + 1, position, self.sampler, self.dataset) from e
            if rank_log is not None:
                idx = batch["index"].tolist() if "index" in batch else None
                rank_log.write(json.dumps({"step": step + 1, "position": position, "index": idx}) + "\n")
            return batch

        nonfinite = self.nonfinite = faults.NonFiniteSteps(cfg.max_nonfinite_steps, self.run_dir, self.rank,
                                                           self.world_size)
        try:
            window_t, window_n = time.perf_counter(), 0
            while step < end:
                metrics = self.train_step(step, next_batch)
                step += 1
                record = metrics.pop("nonfinite", None)
                if record is None:
                    nonfinite.ok()
                else:
                    logger.message("contextvla train: " + nonfinite.skipped(step, cfg.steps, record,
                                                                            self.last_checkpoint))
                metrics["nonfinite_steps"] = float(nonfinite.total)
                self.data_position = stream.position
                window_n += 1
                now = time.perf_counter()
                steps_per_s = window_n / max(now - window_t, 1e-9)
                metrics.update(steps_per_s=steps_per_s, samples_per_s=steps_per_s * cfg.batch_size)
                if window_n >= cfg.logging.every:
                    window_t, window_n = now, 0
                logger.log_step(step, metrics)
                if cfg.checkpoint.every and step % cfg.checkpoint.every == 0 and step < end:
                    self.save_checkpoint(step)
                    saved_at = step
            if step > saved_at:
                self.save_checkpoint(step)
            final_dir = self.save_final() if step >= cfg.steps and cfg.checkpoint.save_final else None
        except (NonFiniteLossError, DataLoadError, CheckpointWriteError) as e:
            logger.message(f"contextvla train: error: {e}")
            raise
        finally:
            logger.close()
            stream.close()
            if rank_log is not None:
                rank_log.close()
        agree = self._ranks_agree(step)
        if self.is_main:
            logger.save_loss_curve()
        result = TrainResult(run_dir=str(self.run_dir), step=step, loss=self.last_loss,
                             final_dir=str(final_dir) if final_dir else None,
                             last_checkpoint=str(self.last_checkpoint) if self.last_checkpoint else None,
                             seconds=time.perf_counter() - t_start, world_size=self.world_size, ranks_agree=agree,
                             nonfinite_steps=nonfinite.total)
        if self.is_main:
            (self.run_dir / "result.json").write_text(json.dumps(result.to_dict(), indent=2) + "\n")
        return result

    # ------------------------------------------------------------------------------------------
    # saving
    # ------------------------------------------------------------------------------------------
    def _check_weights(self, step: int) -> None:
        ok = torch.ones((), device=self.accelerator.device)
        for p in self.model.parameters():
            p = p.to_local() if hasattr(p, "to_local") else p  # FSDP2: this rank's shard
            if p.numel() and not bool(torch.isfinite(p.detach()).all()):
                ok.zero_()
                break
        if self.world_size > 1:
            ok = self.accelerator.reduce(ok, reduction="sum") / self.world_size
        if float(ok) < 1.0:
            raise NonFiniteLossError(step, f"the weights are NaN/inf after step {step} (is the learning rate too "
                                     "high?); training stopped and nothing was saved for this step "
                                     f"(last checkpoint: {self.last_checkpoint or 'none'})")

    def save_checkpoint(self, step: int) -> Path:
        self._check_weights(step)
        acc = self.accelerator
        model_state = self._state_dict()  # collective under FSDP
        training_state = {
            "step": step, "data_position": self.data_position, "world_size": self.world_size,
            "per_device_batch": self.per_device_batch, "grad_accum_steps": self.cfg.grad_accum_steps,
            "batch_size": self.cfg.batch_size, "seed": self.cfg.seed,
            "optimizer": None if self.fsdp or not self.is_main else self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema_num_updates": self.ema.num_updates if self.ema is not None else 0,
        }
        epoch, offset = divmod(self.data_position, self.sampler.batches_per_epoch)
        trainer_state = {"step": step, "loss": self.last_loss, "lr": self.scheduler.get_last_lr()[0],
                         "data_position": self.data_position, "epoch": epoch, "batch_in_epoch": offset,
                         "world_size": self.world_size, "batch_size": self.cfg.batch_size}
        path = ckpt_io.save_checkpoint(
            self.run_dir, step, policy=self.policy, rank=self.rank, is_main=self.is_main,
            barrier=acc.wait_for_everyone, training_state=training_state, trainer_state=trainer_state,
            train_config=self.cfg, optimizer_shard=self._optimizer_shard(),
            ema_state=self.ema.state_dict() if self.ema is not None else None, model_state=model_state,
            drop_names=self.tied, keep_last=self.cfg.checkpoint.keep_last, adapter=self.adapter_meta,
            any_failed=self._any_rank, checksum=self.cfg.checkpoint.checksum)
        self.last_checkpoint = path
        return path

    def _any_rank(self, flag: bool) -> bool:
        """True when ``flag`` is True on any rank (a collective: every rank calls it)."""
        if self.world_size == 1:
            return bool(flag)
        t = torch.tensor([1.0 if flag else 0.0], device=self.accelerator.device)
        return float(self.accelerator.reduce(t, reduction="sum")) > 0

    def save_final(self) -> Path:
        """``<run>/final``: the policy (EMA weights when enabled), written atomically."""
        acc = self.accelerator
        final, tmp = self.run_dir / FINAL_DIR, self.run_dir / f".tmp-{FINAL_DIR}"
        ctx = self.ema.applied(self.policy) if self.ema is not None else nullcontext()
        error = None
        with ctx:
            model_state = self._state_dict()
            if self.is_main:
                def write(d: Path) -> None:
                    ckpt_io.save_policy_dir(self.policy, d, model_state, self.tied, self.adapter_meta)
                    self.cfg.save(d / ckpt_io.CONFIG_NAME)

                error = ckpt_io.replace_dir(final, tmp, write, checksum=self.cfg.checkpoint.checksum)
        if self._any_rank(error is not None):
            raise CheckpointWriteError(self.cfg.steps, str(final), f"cannot write {final}: "
                                       f"{ckpt_io.describe_write_error(error, self.run_dir)}; the last checkpoint "
                                       f"{self.last_checkpoint or self.resumed_from or '(none)'} is intact "
                                       "(--resume writes final/ again)")
        acc.wait_for_everyone()
        return final

    # ------------------------------------------------------------------------------------------
    def _open_rank_log(self):
        if not self.cfg.logging.rank_logs:
            return None
        d = self.run_dir / "rank_logs"
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"rank{self.rank}.jsonl"
        f = path.open("a" if self.resumed_from is not None else "w")
        if self.shards is not None:  # what this rank holds of the FSDP units' parameters
            f.write(json.dumps({"fsdp_shards": self.shards}) + "\n")
        return f

    def _ranks_agree(self, step: int) -> bool | None:
        """DDP: all-gather a weights digest and compare (a diverged rank is a bug worth knowing)."""
        digest = None if self.fsdp else weights_digest(self.policy)
        if self.cfg.logging.rank_logs and digest is not None:
            with (self.run_dir / "rank_logs" / f"rank{self.rank}.jsonl").open("a") as f:
                f.write(json.dumps({"final_step": step, "final_digest": digest}) + "\n")
        if self.world_size == 1 or digest is None:
            return None
        code = torch.tensor([int(digest[:15], 16)], dtype=torch.int64, device=self.accelerator.device)
        codes = self.accelerator.gather(code).tolist()
        agree = len(set(codes)) == 1
        if not agree and self.is_main:
            warnings.warn(f"the {self.world_size} ranks ended with different weights (digests {codes})")
        return agree

    def _summary(self) -> str:
        c, p = self.cfg, self.param_counts
        frozen = ", ".join(f"{k}={v:,}" for k, v in self.frozen.items()) or "none"
        if self.lora_params:
            frozen += "; LoRA " + ", ".join(f"{k}={v:,}" for k, v in self.lora_params.items())
        where = f"resuming from {self.resumed_from} at step {self.start_step}" if self.resumed_from else "from step 0"
        return (f"contextvla train: {self.run_dir} | policy {self.policy_config.preset} "
                f"({p['trainable']:,} trainable / {p['total']:,} params; frozen: {frozen}) | "
                f"{len(self.dataset)} samples | {self.world_size} process(es) x {self.per_device_batch} x "
                f"{c.grad_accum_steps} accum = batch {c.batch_size} | {self.precision} on {self.accelerator.device} | "
                f"{c.steps} steps, {where}")


def train(config: TrainConfig, resume: bool | str | Path = False, **kwargs: Any) -> TrainResult:
    """Shorthand: ``Trainer(config, resume=resume, **kwargs).train()``."""
    return Trainer(config, resume=resume, **kwargs).train()
