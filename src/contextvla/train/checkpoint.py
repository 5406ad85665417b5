"""Checkpoints: written atomically, pruned to the last N, loaded for an exact resume.

Layout of ``<run>/checkpoints/step_00000010/`` (a policy directory: ``ContextVLAPolicy.from_pretrained``
opens it as it is)::

    config.json  model.safetensors  stats.json     the policy (weights, config, normalization stats)
    adapter.safetensors  adapter_config.json       LoRA runs: only the trained tensors + the base reference,
                                                   instead of model.safetensors (``contextvla.adapters``)
    ema.safetensors                                EMA weights (when the EMA is enabled)
    training_state.pt                              optimizer + scheduler state, step, data position
    optimizer.rank<r>.pt                           per-rank optimizer shards instead (FSDP)
    rng.rank<r>.pt                                 python / numpy / torch (/ CUDA) RNG states of every rank
    trainer_state.json                             step, loss, lr, data position (human readable)
    train_config.yaml                              the resolved run config

Atomicity: everything is written into ``checkpoints/.tmp-step_NNNNNNNN``, flushed to disk, then the
directory is renamed to ``step_NNNNNNNN``. A directory named ``step_*`` is therefore always
complete; a crash leaves at most a ``.tmp-*`` directory, removed by the next run.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, load_model, save_file

CHECKPOINTS_DIR = "checkpoints"
STATE_NAME = "training_state.pt"
TRAINER_STATE_NAME = "trainer_state.json"
EMA_NAME = "ema.safetensors"
CONFIG_NAME = "train_config.yaml"
FORMAT_VERSION = 1
_STEP_DIR = re.compile(r"^step_(\d{8,})$")


def step_dir_name(step: int) -> str:
    return f"step_{step:08d}"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _STEP_DIR.match(p.name)
        if m and p.is_dir() and (p / TRAINER_STATE_NAME).is_file():
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def is_checkpoint(path: str | Path) -> bool:
    p = Path(path)
    return (p / TRAINER_STATE_NAME).is_file() and (p / STATE_NAME).is_file()


def resolve_resume(resume: bool | str | Path | None, run_dir: Path) -> Path | None:
    """``True``: the latest checkpoint of ``run_dir`` (None if there is none); a path: that checkpoint,
    or the latest checkpoint of that run directory."""
    if resume in (None, False):
        return None
    if resume is True:
        return latest_checkpoint(run_dir)
    p = Path(resume)
    if is_checkpoint(p):
        return p
    latest = latest_checkpoint(p)
    if latest is None:
        raise FileNotFoundError(f"--resume {p}: neither a checkpoint directory nor a run directory with checkpoints")
    return latest


def clean_stale(run_dir: str | Path) -> None:
    """Remove ``.tmp-*`` directories left by an interrupted save."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    if root.is_dir():
        for p in root.glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True)


def rng_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(), "numpy": (name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _fsync_tree(root: Path) -> None:
    for dirpath, _, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    _fsync_dir(root)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def tied_duplicates(module: torch.nn.Module) -> set[str]:
    """State-dict names that share storage with an earlier name (tied weights): left out of a saved
    full state dict, as ``safetensors.torch.save_model`` does, so ``load_model(strict=True)`` accepts it."""
    seen: dict[tuple[int, int, tuple[int, ...]], str] = {}
    drop = set()
    for name, t in module.state_dict(keep_vars=True).items():
        if t.numel() == 0 or t.device.type == "meta":
            continue
        key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape))
        if key in seen:
            drop.add(name)
        else:
            seen[key] = name
    return drop


def save_policy_dir(policy: Any, directory: Path, model_state: dict[str, torch.Tensor] | None = None,
                    drop_names: set[str] | frozenset[str] = frozenset(), adapter: dict[str, Any] | None = None) -> None:
    """The policy files (config.json, model.safetensors, stats.json, head assets) from ``policy`` or a
    gathered full ``model_state`` (FSDP; ``drop_names``: tied duplicates to leave out). ``adapter``
    (LoRA runs): an adapter checkpoint instead, the trained tensors and this reference to the base
    (``contextvla.adapters``)."""
    if adapter is not None:
        from ..adapters import save_adapter_dir

        save_adapter_dir(policy, directory, adapter, model_state)
        return
    if model_state is None:
        policy.save_pretrained(directory)
        return
    policy.save_metadata(directory)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model_state.items() if k not in drop_names}
    save_file(tensors, str(directory / "model.safetensors"), metadata={"format": "pt"})


def save_checkpoint(run_dir: Path, step: int, *, policy: Any, rank: int, is_main: bool,
                    barrier: Callable[[], None], training_state: dict[str, Any], trainer_state: dict[str, Any],
                    train_config: Any, optimizer_shard: dict[str, Any] | None = None,
                    ema_state: dict[str, torch.Tensor] | None = None,
                    model_state: dict[str, torch.Tensor] | None = None, drop_names: frozenset[str] = frozenset(),
                    keep_last: int = 0, adapter: dict[str, Any] | None = None) -> Path:
    """Write checkpoint ``step`` (every rank calls this; rank 0 writes the shared files)."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    name = step_dir_name(step)
    tmp, final = root / f".tmp-{name}", root / name
    if is_main:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    barrier()
    torch.save(rng_state(), tmp / f"rng.rank{rank}.pt")
    if optimizer_shard is not None:
        torch.save(optimizer_shard, tmp / f"optimizer.rank{rank}.pt")
    if is_main:
        save_policy_dir(policy, tmp, model_state, drop_names, adapter)
        if ema_state is not None:
            save_file({k: v.detach().cpu().contiguous() for k, v in ema_state.items()}, str(tmp / EMA_NAME),
                      metadata={"format": "pt"})
        torch.save({"format_version": FORMAT_VERSION, **training_state}, tmp / STATE_NAME)
        train_config.save(tmp / CONFIG_NAME)
        (tmp / TRAINER_STATE_NAME).write_text(json.dumps({**trainer_state, "saved_at": time.time()}, indent=2) + "\n")
    barrier()
    if is_main:
        _fsync_tree(tmp)
        if final.exists():  # re-saving a step (resumed from an older checkpoint): swap, never leave none
            trash = root / f".tmp-old-{name}"
            shutil.rmtree(trash, ignore_errors=True)
            os.rename(final, trash)
            os.rename(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(tmp, final)
        _fsync_dir(root)
        if keep_last > 0:
            for old in list_checkpoints(run_dir)[:-keep_last]:
                shutil.rmtree(old, ignore_errors=True)
    barrier()
    return final


def load_training_state(ckpt: Path) -> dict[str, Any]:
    state = torch.load(ckpt / STATE_NAME, map_location="cpu", weights_only=True)
    if state.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{ckpt}: checkpoint format {state.get('format_version')} is not {FORMAT_VERSION}")
    return state


def load_rng(ckpt: Path, rank: int) -> dict[str, Any] | None:
    path = ckpt / f"rng.rank{rank}.pt"
    return torch.load(path, map_location="cpu", weights_only=True) if path.is_file() else None


def load_optimizer_shard(ckpt: Path, rank: int) -> dict[str, Any]:
    path = ckpt / f"optimizer.rank{rank}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: a sharded (FSDP) checkpoint resumes only with the same "
                                "number of processes it was saved with")
    return torch.load(path, map_location="cpu", weights_only=True)


def load_weights(policy: torch.nn.Module, ckpt: Path) -> None:
    if not (ckpt / "model.safetensors").is_file() and (ckpt / "adapter_config.json").is_file():
        raise FileNotFoundError(f"{ckpt} is a LoRA adapter checkpoint (no model.safetensors): merge it first with "
                                f"`contextvla export --merge {ckpt} --out DIR` and start from DIR")
    load_model(policy, str(ckpt / "model.safetensors"), strict=True)


def load_ema(ckpt: Path) -> dict[str, torch.Tensor] | None:
    path = ckpt / EMA_NAME
    return load_file(str(path)) if path.is_file() else None
