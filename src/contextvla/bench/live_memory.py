"""The peak of live tensor memory during a block of code, on any device: what
``torch.cuda.max_memory_allocated`` reports on a GPU, measured on a CPU too.

A CPU process's resident set (RSS) is not what a GPU would hold: glibc keeps freed blocks, the
CPU kernels (oneDNN, BLAS) allocate scratch space outside PyTorch's tensors, and the pages of
the weights count once they are touched. :class:`LiveTensorPeak` counts instead the bytes of the
tensor storages that ATen ops create while it is active and that are still alive, and keeps the
maximum: the tensor memory a device allocator would have to provide at once (before its rounding
and fragmentation). Storages that exist before (weights, optimizer states, the batch) are not
counted; :func:`resident_bytes` gives their size.

Implementation: a ``TorchDispatchMode`` sees every op's outputs (forward, backward and the
optimizer step; the autograd engine runs the mode on its threads), and a weak reference on each
new storage subtracts its bytes when it is freed.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map_only


class LiveTensorPeak(TorchDispatchMode):
    """``with LiveTensorPeak(ignore=tensors) as live: step()`` -> ``live.peak``: the most bytes
    of tensor storage created inside the block that were alive at once; ``live.live``: those
    still alive at the end (e.g. the gradients a step leaves)."""

    def __init__(self, ignore: Iterable[torch.Tensor] = ()):
        super().__init__()
        self.live = 0
        self.peak = 0
        self._refs: dict[int, weakref.ref] = {}
        self._known = {t.untyped_storage().data_ptr() for t in ignore}

    def _add(self, t: torch.Tensor) -> None:
        if t.device.type == "meta":
            return
        storage = t.untyped_storage()
        key = storage.data_ptr()
        if not key or key in self._refs or key in self._known:
            return
        n = storage.nbytes()

        def freed(_ref: Any, key: int = key, n: int = n) -> None:
            self.live -= n
            self._refs.pop(key, None)

        self._refs[key] = weakref.ref(storage, freed)
        self.live += n
        self.peak = max(self.peak, self.live)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001 (the dispatch protocol)
        out = func(*args, **(kwargs or {}))
        tree_map_only(torch.Tensor, self._add, out)
        return out


def resident_tensors(module: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None,
                     *more: Any) -> list[torch.Tensor]:
    """The tensors a training step finds allocated: parameters, buffers, optimizer states and any
    tensors among ``more`` (e.g. the values of a batch dict)."""
    out = [*module.parameters(), *module.buffers()]
    if optimizer is not None:
        out += [t for state in optimizer.state.values() for t in state.values() if isinstance(t, torch.Tensor)]
    for m in more:
        vals = m.values() if isinstance(m, dict) else m if isinstance(m, (list, tuple)) else [m]
        out += [v for v in vals if isinstance(v, torch.Tensor)]
    return out


def resident_bytes(tensors: Iterable[torch.Tensor]) -> int:
    """Bytes of the distinct storages behind ``tensors``."""
    seen: dict[int, int] = {}
    for t in tensors:
        s = t.untyped_storage()
        seen[s.data_ptr()] = s.nbytes()
    return sum(seen.values())
