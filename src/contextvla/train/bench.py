"""Is the data loader the bottleneck? Loader samples/s against train steps/s, for one train config.

``loader_vs_step(config)`` builds the run exactly as ``contextvla train`` would (same dataset,
windows, workers, per-process batch, model, precision) in a temporary run directory, then times

- the loader alone: ``loader_batches`` batches through the run's sharded DataLoader (after
  ``warmup_batches``), as samples/s;
- the train step alone: ``train_steps`` optimizer steps on one batch held in memory (after
  ``warmup_steps``), as steps/s and samples/s.

``loader_over_train`` = loader samples/s / train samples/s, both per process (a process's loader
must supply ``batch_size / world_size`` samples per step); below 1 the GPU/CPU would wait for data.
Without ``dataset.path`` a synthetic dataset shaped for the policy (its cameras, image size,
state/action dims) is written to a temporary directory. Returns a JSON-able dict.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import torch


def _as_config(config: Any, overrides: Any = ()):
    from .config import TrainConfig, load_config, resolve_dict

    if isinstance(config, TrainConfig):
        if not overrides:
            return copy.deepcopy(config)
        return TrainConfig.from_dict(resolve_dict(config.to_dict(), overrides))
    if isinstance(config, dict):
        return TrainConfig.from_dict(resolve_dict(config, overrides))
    return load_config(config, overrides)


def loader_vs_step(config: Any, *, overrides: Any = (), loader_batches: int = 20, warmup_batches: int = 2,
                   train_steps: int = 5, warmup_steps: int = 1, synthetic_episodes: int = 4,
                   synthetic_length: int = 100) -> dict[str, Any]:
    """``config``: a TrainConfig, a config dict, or a YAML/JSON path; ``overrides``: dotted strings."""
    from ..data.bench import write_synthetic_dataset
    from .loop import Trainer

    cfg = _as_config(config, overrides)
    with tempfile.TemporaryDirectory(prefix="contextvla-bench-") as tmp:
        synthetic = not cfg.dataset.path
        if synthetic:
            pc = cfg.policy_config()
            root = write_synthetic_dataset(Path(tmp) / "dataset", episodes=synthetic_episodes, length=synthetic_length,
                                           cameras=tuple(pc.cameras), image_size=tuple(pc.image_size),
                                           state_dim=pc.state_dim, action_dim=pc.action_dim,
                                           fps=int(pc.conventions.fps or 20))
            cfg = dataclasses.replace(cfg, dataset=dataclasses.replace(cfg.dataset, path=str(root)))
        cfg = dataclasses.replace(
            cfg, output_dir=str(Path(tmp) / "run"), overwrite=True,
            logging=dataclasses.replace(cfg.logging, tensorboard=False, wandb=False, progress_bar=False),
        )
        trainer = Trainer(cfg).setup()
        loader = _time_loader(trainer, loader_batches, warmup_batches)
        train = _time_steps(trainer, train_steps, warmup_steps)
    pc = trainer.policy_config
    ratio = loader["samples_per_s"] / train["samples_per_s"] if train["samples_per_s"] else float("inf")
    return {
        "loader": loader,
        "train": train,
        "loader_over_train": ratio,
        "bottleneck": "data loader" if ratio < 1.0 else "train step",
        "setup": {
            "policy_preset": pc.preset, "mode": pc.mode, "num_frames": pc.input_frames, "frame_stride": pc.frame_stride,
            "cameras": list(pc.cameras), "image_size": list(pc.image_size), "action_horizon": pc.action_horizon,
            "parameters": trainer.param_counts, "world_size": trainer.world_size,
            "per_device_batch": trainer.per_device_batch, "batch_size": cfg.batch_size,
            "grad_accum_steps": cfg.grad_accum_steps, "precision": trainer.precision,
            "device": str(trainer.accelerator.device), "num_workers": cfg.dataset.num_workers,
            "dataset": "synthetic" if synthetic else str(cfg.dataset.path), "dataset_samples": len(trainer.dataset),
            "torch_threads": torch.get_num_threads(), "machine": platform.machine(),
        },
    }


def _time_loader(trainer: Any, batches: int, warmup: int) -> dict[str, Any]:
    from .data import BatchStream

    cfg = trainer.cfg
    stream = BatchStream(trainer.dataset, trainer.sampler, num_workers=cfg.dataset.num_workers,
                         prefetch_factor=cfg.dataset.prefetch_factor)
    t0 = time.perf_counter()
    for _ in range(warmup):
        next(stream)
    t1 = time.perf_counter()
    for _ in range(batches):
        next(stream)
    seconds = time.perf_counter() - t1
    stream.close()
    n = batches * trainer.per_device_batch
    return {"samples_per_s": n / seconds, "batches_per_s": batches / seconds, "seconds": seconds,
            "startup_seconds": t1 - t0, "batches": batches, "per_device_batch": trainer.per_device_batch,
            "num_workers": cfg.dataset.num_workers}


def _time_steps(trainer: Any, steps: int, warmup: int) -> dict[str, Any]:
    from torch.utils.data import default_collate

    batch = default_collate([trainer.dataset[i] for i in range(trainer.per_device_batch)])
    for s in range(warmup):
        trainer.train_step(s, lambda: batch)
    sync = torch.cuda.synchronize if trainer.accelerator.device.type == "cuda" else (lambda: None)
    sync()
    t0 = time.perf_counter()
    for s in range(steps):
        trainer.train_step(warmup + s, lambda: batch)
    sync()
    seconds = time.perf_counter() - t0
    per_step = trainer.per_device_batch * trainer.cfg.grad_accum_steps  # what this process's loader must supply
    return {"steps_per_s": steps / seconds, "samples_per_s": steps * per_step / seconds, "seconds": seconds,
            "steps": steps, "samples_per_step_per_process": per_step}


class SyntheticWindows(torch.utils.data.Dataset):
    """In-memory random samples shaped for a policy (its cameras, frames, image size, state /
    action dims): trains the real trainer without a dataset on disk or a video decoder."""

    def __init__(self, policy_config: Any, size: int = 256, seed: int = 0):
        self.cfg, self.size, self.seed = policy_config, int(size), int(seed)

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict[str, Any]:
        cfg = self.cfg
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + i)
        h, w = cfg.image_size
        item: dict[str, Any] = {f"observation.images.{c}": torch.rand(cfg.input_frames, 3, h, w, generator=g)
                                for c in cfg.cameras}
        item["observation.state"] = torch.randn(cfg.state_dim, generator=g)
        item["action"] = torch.randn(cfg.action_horizon, cfg.action_dim, generator=g)
        item["task"] = "pick up the cube"
        item["index"] = torch.tensor(i)
        return item

    @property
    def stats(self) -> dict[str, Any]:
        return {k: {"mean": [0.0] * d, "std": [1.0] * d, "min": [-3.0] * d, "max": [3.0] * d, "q01": [-2.3] * d,
                    "q99": [2.3] * d} for k, d in (("observation.state", self.cfg.state_dim),
                                                   ("action", self.cfg.action_dim))}


def train_in_memory(config: Any, *, overrides: Any = (), steps: int = 200, samples: int = 256,
                    output_dir: str | Path | None = None) -> dict[str, Any]:
    """``steps`` optimizer steps of the trainer on :class:`SyntheticWindows` (no periodic checkpoint,
    no final policy): steps/s, the loss at the start and the end, the device and its peak memory.
    ``output_dir``: the run directory (every process of a distributed run must get the same one);
    default a temporary directory (one process)."""
    from .loop import Trainer

    cfg = _as_config(config, overrides)
    with tempfile.TemporaryDirectory(prefix="contextvla-train-steps-") as tmp:
        cfg = dataclasses.replace(
            cfg, steps=steps, output_dir=str(output_dir or Path(tmp) / "run"), overwrite=True,
            checkpoint=dataclasses.replace(cfg.checkpoint, every=0, save_final=False),
            logging=dataclasses.replace(cfg.logging, tensorboard=False, wandb=False, progress_bar=False,
                                        loss_curve=False, every=max(1, steps // 10)),
            dataset=dataclasses.replace(cfg.dataset, num_workers=0))
        data = SyntheticWindows(cfg.policy_config(), samples, cfg.seed)
        trainer = Trainer(cfg, dataset=data, stats=data.stats)
        trainer.setup()
        on_cuda = trainer.accelerator.device.type == "cuda"
        if on_cuda:
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        result = trainer.train()
        seconds = time.perf_counter() - t0
        records = [json.loads(x) for x in (Path(result.run_dir) / "metrics.jsonl").read_text().splitlines()]
    out = {"steps": result.step, "seconds": seconds, "steps_per_s": result.step / seconds,
           "first_loss": records[0]["loss"] if records else None, "last_loss": result.loss,
           "device": str(trainer.accelerator.device), "precision": trainer.precision,
           "batch_size": cfg.batch_size, "policy_preset": trainer.policy_config.preset,
           "parameters": trainer.param_counts, "distributed": trainer.accelerator.distributed_type.name,
           "world_size": trainer.world_size,
           # FSDP units: FSDP1 wrappers, or FSDP2's classes (FSDPDecoderBlock, ...; the root included)
           "fsdp_units": sum(type(m).__name__ == "FullyShardedDataParallel" or type(m).__name__.startswith("FSDP")
                             for m in trainer.model.modules())}
    if on_cuda:
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out
