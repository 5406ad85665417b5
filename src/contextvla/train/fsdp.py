"""FSDP2 (``torch.distributed.fsdp.fully_shard``) where accelerate does not shard: CPU processes.

accelerate applies FSDP (1 or 2) on GPUs only; on CPU processes (gloo) the trainer shards the
policy itself with this module, so the same ``distributed.strategy=fsdp`` config trains on both.
Units are whole decoder blocks (``backbones.blocks.DecoderBlock``: one module call per block, so
the unit's all-gather runs before the block and its reshard after), the SigLIP layers, and the
root (everything else). Parameter names (and so checkpoints) are those of the unsharded policy.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn


def _dtensor(t: Any) -> bool:
    return hasattr(t, "to_local") and hasattr(t, "placements")


def shard(policy: nn.Module, unit_names: list[str]) -> dict[str, Any]:
    """``fully_shard`` every module whose class name is in ``unit_names`` (innermost first), then
    the root; returns how many units there are and how many parameter elements this rank holds."""
    from torch.distributed.fsdp import fully_shard

    units = [m for m in policy.modules() if _is_unit(m, unit_names) and m is not policy]
    for m in reversed(units):  # modules() is pre-order: children after parents, so reversed = innermost first
        fully_shard(m)
    fully_shard(policy)
    return shard_report(policy, unit_names)


def _is_unit(m: nn.Module, unit_names: list[str]) -> bool:
    return any(c.__name__ in unit_names for c in type(m).__mro__)  # fully_shard subclasses it (FSDPDecoderBlock)


def shard_report(policy: nn.Module, unit_names: list[str]) -> dict[str, Any]:
    """Elements of the units' parameters this rank holds against their full size."""
    local = full = units = 0
    for m in policy.modules():
        if _is_unit(m, unit_names) and m is not policy:
            units += 1
            for p in m.parameters():
                full += p.numel()
                local += p.to_local().numel() if _dtensor(p) else p.numel()
    return {"units": units, "unit_params_full": full, "unit_params_local": local}


def local(t: torch.Tensor) -> torch.Tensor:
    return t.to_local() if _dtensor(t) else t


def full_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The unsharded state dict (a collective: every rank calls it), on the CPU, under the
    policy's own parameter names."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def local_optimizer_state(optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """This rank's optimizer state with plain tensors (its shards), loadable by the same rank of a
    run with the same number of processes (:func:`load_local_optimizer_state`)."""
    state = optimizer.state_dict()
    return {"state": {k: {n: local(v) for n, v in s.items()} for k, s in state["state"].items()},
            "param_groups": state["param_groups"]}


def load_local_optimizer_state(optimizer: torch.optim.Optimizer, saved: dict[str, Any]) -> None:
    """Put shards saved by :func:`local_optimizer_state` back, as DTensors laid out like their parameters."""
    from torch.distributed.tensor import DTensor

    params = [p for g in optimizer.param_groups for p in g["params"]]
    state = {}
    for k, s in saved["state"].items():
        p = params[int(k)]
        state[k] = {n: (DTensor.from_local(v, p.device_mesh, p.placements, shape=p.shape, stride=p.stride())
                        if _dtensor(p) and v.ndim else v) for n, v in s.items()}
    optimizer.load_state_dict({"state": state, "param_groups": saved["param_groups"]})


@contextmanager
def gradient_sync(model: nn.Module, enabled: bool) -> Iterator[None]:
    """Skip the gradients' reduce-scatter for the micro-batches of an accumulation (FSDP2's no_sync)."""
    model.set_requires_gradient_sync(enabled)
    try:
        yield
    finally:
        model.set_requires_gradient_sync(True)
