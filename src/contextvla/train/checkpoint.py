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

    manifest.json                                  size and sha256 of every other file (written last)

Atomicity: everything is written into ``checkpoints/.tmp-step_NNNNNNNN`` (next to the target, same
file system), the manifest last, every file and the directory fsync'ed, then the directory is
renamed to ``step_NNNNNNNN`` and the parent fsync'ed. A directory named ``step_*`` is therefore
always complete; a crash leaves at most a ``.tmp-*`` directory, removed by the next run. A write
that fails (a full disk: ``ENOSPC``) removes its ``.tmp-*`` directory and raises
:class:`~.errors.CheckpointWriteError` naming the step and the path; the previous checkpoint is
untouched (old checkpoints are pruned only after a new one is complete).

Resuming (:func:`select_resume`) checks the manifest (sizes and sha256; checkpoints written before
manifests existed: the files are present and their headers parse) and takes the newest checkpoint
that passes; a damaged newer one is named in a warning and moved to ``checkpoints/damaged-step_*``
(kept for inspection, never pruned, never resumed from).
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
MANIFEST_NAME = "manifest.json"
DAMAGED_PREFIX = "damaged-"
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
    """``True``: the latest good checkpoint of ``run_dir`` (None if there is none); a path: that checkpoint,
    or the latest good checkpoint of that run directory (see :func:`select_resume`)."""
    return select_resume(resume, run_dir)[0]


def select_resume(resume: bool | str | Path | None, run_dir: Path) -> tuple[Path | None, list[str], list[Path]]:
    """(checkpoint to resume from, warnings, damaged checkpoints newer than it).

    A run directory (``resume=True``: ``run_dir``): the newest checkpoint whose files pass
    :func:`checkpoint_problems`; the damaged newer ones are named in the warning (move them aside with
    :func:`set_aside`). An explicit checkpoint directory must pass itself (ValueError otherwise).
    Every checkpoint damaged: ValueError naming each."""
    if resume in (None, False):
        return None, [], []
    if resume is not True and is_checkpoint(resume):
        problems = checkpoint_problems(Path(resume))
        if problems:
            raise ValueError(f"--resume {resume}: the checkpoint is damaged: {'; '.join(problems)} (resume from "
                             "its run directory to fall back to the newest good checkpoint)")
        return Path(resume), [], []
    run = Path(run_dir) if resume is True else Path(resume)
    ckpts = list_checkpoints(run)
    if not ckpts:
        if resume is True:
            return None, [], []
        raise FileNotFoundError(f"--resume {run}: neither a checkpoint directory nor a run directory with checkpoints")
    damaged: list[tuple[Path, list[str]]] = []
    for ckpt in reversed(ckpts):
        problems = checkpoint_problems(ckpt)
        if not problems:
            notes = []
            if damaged:
                what = "; ".join(f"{p.name}: {', '.join(probs[:3])}" for p, probs in damaged)
                notes.append(f"--resume: the latest checkpoint{'s' if len(damaged) > 1 else ''} "
                             f"{', '.join(str(p) for p, _ in damaged)} {'are' if len(damaged) > 1 else 'is'} damaged "
                             f"({what}); resuming from {ckpt} (step {_step_of(ckpt)}), the newest good one; "
                             f"the damaged one(s) are moved to {DAMAGED_PREFIX}<name> next to it")
            return ckpt, notes, [p for p, _ in damaged]
        damaged.append((ckpt, problems))
    raise ValueError(f"--resume: every checkpoint of {run} is damaged: "
                     + "; ".join(f"{p}: {', '.join(probs[:3])}" for p, probs in damaged)
                     + " (start the run over with overwrite=true)")


def _step_of(ckpt: Path) -> int:
    m = _STEP_DIR.match(ckpt.name)
    return int(m.group(1)) if m else -1


def set_aside(damaged: list[Path]) -> list[Path]:
    """Rename damaged checkpoints to ``damaged-step_*`` (never listed, pruned or resumed from)."""
    moved = []
    for p in damaged:
        target = p.with_name(DAMAGED_PREFIX + p.name)
        n = 1
        while target.exists():
            target, n = p.with_name(f"{DAMAGED_PREFIX}{p.name}.{n}"), n + 1
        if p.exists():
            os.rename(p, target)
            moved.append(target)
    if moved:
        _fsync_dir(moved[0].parent)
    return moved


def _sha256(path: Path) -> str:
    from ..data.format import sha256_file

    return sha256_file(path)


def write_manifest(directory: Path) -> dict[str, Any]:
    """``manifest.json``: size and sha256 of every file under ``directory`` (relative paths)."""
    files = {}
    for path in sorted(Path(directory).rglob("*")):
        if path.is_file() and path.name != MANIFEST_NAME:
            rel = str(path.relative_to(directory))
            files[rel] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
    manifest = {"format_version": 1, "files": files}
    (Path(directory) / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def checkpoint_problems(ckpt: Path) -> list[str]:
    """What is wrong with a checkpoint's files (empty: usable). With a manifest: every listed file is
    present with its size and sha256. Without one (older checkpoints): the required files are present,
    ``trainer_state.json`` parses, safetensors headers parse and ``training_state.pt`` loads."""
    ckpt = Path(ckpt)
    manifest_path = ckpt / MANIFEST_NAME
    if manifest_path.is_file():
        try:
            files = json.loads(manifest_path.read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            return [f"{MANIFEST_NAME} is unreadable ({e})"]
        problems = []
        for rel, want in files.items():
            path = ckpt / rel
            if not path.is_file():
                problems.append(f"{rel} is missing")
            elif path.stat().st_size != want["bytes"]:
                problems.append(f"{rel} is {path.stat().st_size} bytes, {want['bytes']} were written (truncated?)")
            elif _sha256(path) != want["sha256"]:
                problems.append(f"{rel}: sha256 differs from the one written (corrupted)")
        return problems
    problems = [f"{name} is missing" for name in (TRAINER_STATE_NAME, STATE_NAME) if not (ckpt / name).is_file()]
    if problems:
        return problems
    try:
        json.loads((ckpt / TRAINER_STATE_NAME).read_text())
        torch.load(ckpt / STATE_NAME, map_location="cpu", weights_only=True)
    except Exception as e:
        return [f"cannot read the training state ({type(e).__name__}: {e})"]
    from safetensors import safe_open

    for path in sorted(ckpt.glob("*.safetensors")):
        try:
            with safe_open(str(path), framework="pt") as f:
                f.keys()
        except Exception as e:
            problems.append(f"{path.name} is unreadable ({type(e).__name__}: {e})")
    return problems


def clean_stale(run_dir: str | Path) -> None:
    """Remove ``.tmp-*`` directories left by an interrupted save."""
    root = Path(run_dir) / CHECKPOINTS_DIR
    if root.is_dir():
        for p in root.glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True)


def rng_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(),
             "numpy": (name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached),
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
        _fsync_dir(Path(dirpath))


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
                    keep_last: int = 0, adapter: dict[str, Any] | None = None,
                    any_failed: Callable[[bool], bool] | None = None, checksum: bool = True) -> Path:
    """Write checkpoint ``step`` (every rank calls this; rank 0 writes the shared files).

    ``any_failed(flag)``: True when ``flag`` is True on any rank (a collective; default: this
    process's flag). A write error on any rank removes the temporary directory and raises
    :class:`~.errors.CheckpointWriteError` on every rank; nothing else is touched."""
    from .errors import CheckpointWriteError

    any_failed = any_failed or (lambda flag: flag)
    root = Path(run_dir) / CHECKPOINTS_DIR
    name = step_dir_name(step)
    tmp, final = root / f".tmp-{name}", root / name
    previous = latest_checkpoint(run_dir)
    error: BaseException | None = None

    def fail(e: BaseException | None) -> CheckpointWriteError:
        if is_main:
            shutil.rmtree(tmp, ignore_errors=True)  # give the space back; the previous checkpoint is untouched
        why = describe_write_error(e, root)
        return CheckpointWriteError(step, str(final), f"cannot write the checkpoint of step {step} to {final}: {why}; "
                                    f"nothing of it was kept and training stopped after step {step}; the previous "
                                    f"checkpoint {previous or '(none)'} is intact; free space and continue with "
                                    "--resume")

    try:
        if is_main:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
    except OSError as e:
        error = e
    if any_failed(error is not None):
        raise fail(error)
    try:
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
            (tmp / TRAINER_STATE_NAME).write_text(json.dumps({**trainer_state, "saved_at": time.time()}, indent=2)
                                                  + "\n")
    except Exception as e:  # OSError; torch.save and safetensors report a full disk as their own errors
        error = e
    if any_failed(error is not None):
        raise fail(error)
    try:
        if is_main:
            if checksum:
                write_manifest(tmp)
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
    except OSError as e:
        error = e
    if any_failed(error is not None):
        raise fail(error)
    if is_main and keep_last > 0:
        for old in list_checkpoints(run_dir)[:-keep_last]:
            shutil.rmtree(old, ignore_errors=True)
    barrier()
    return final


def replace_dir(target: Path, tmp: Path, write: Callable[[Path], None], *, checksum: bool = True) -> Exception | None:
    """Write a directory atomically: ``write(tmp)``, the manifest, fsync, then swap it for ``target``
    (an old ``target`` is renamed away first and removed last: a complete one always exists).
    Returns the error (the temporary directory removed, ``target`` untouched) or None."""
    trash = target.with_name(f".tmp-old-{target.name}")
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        write(tmp)
        if checksum:
            write_manifest(tmp)
        _fsync_tree(tmp)
        if target.exists():
            shutil.rmtree(trash, ignore_errors=True)
            os.rename(target, trash)
        os.rename(tmp, target)
        shutil.rmtree(trash, ignore_errors=True)
        _fsync_dir(target.parent)
    except Exception as e:  # a full disk comes as OSError, or torch's / safetensors' own error
        shutil.rmtree(tmp, ignore_errors=True)
        if trash.exists() and not target.exists():
            os.rename(trash, target)
        return e
    return None


def describe_write_error(e: BaseException | None, where: Path) -> str:
    """An OSError as ``strerror (errno N)``; other errors (torch.save's zip writer says "unexpected pos")
    with the free space left, which tells a full disk."""
    if e is None:
        return "another process failed to write its part"
    if isinstance(e, OSError) and e.errno:
        return f"{e.strerror or e} (errno {e.errno})"
    text = f"{type(e).__name__}: {e}"
    try:
        free = shutil.disk_usage(where if where.exists() else where.parent).free
    except OSError:
        return text
    if free < 16 * 2**20:
        return f"No space left on device ({free:,} bytes free on that file system; the writer said: {text})"
    return f"{text} ({free / 2**30:.1f} GiB free on that file system)"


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
