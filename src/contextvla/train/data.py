"""Deterministic, resumable, rank-sharded batches.

Every epoch has a permutation of the dataset fixed by ``(seed, epoch)``. It is cut into *global
micro-batches* of ``per_device_batch * world_size`` samples; rank ``r`` takes the ``r``-th slice
of each. So the processes see disjoint halves (thirds, ...) of every global batch, and the
position in the data is one number, the count of global micro-batches consumed, identical on all
ranks and independent of DataLoader workers and prefetching. Resuming = starting the sampler at
that position. The incomplete tail of an epoch is dropped (every step has the full batch).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate


def mix_seed(*parts: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence hashing: well spread, platform independent)."""
    state = np.random.SeedSequence([int(p) & 0xFFFFFFFFFFFFFFFF for p in parts]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & 0x7FFFFFFFFFFFFFFF


class ShardedBatchSampler(Sampler[list[int]]):
    """Yields this rank's slice of each global micro-batch, from a settable position."""

    def __init__(self, num_samples: int, per_device_batch: int, world_size: int = 1, rank: int = 0,
                 seed: int = 0, shuffle: bool = True):
        if per_device_batch < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad sharding: per_device_batch={per_device_batch}, world_size={world_size}, rank={rank}")
        self.num_samples, self.per_device_batch = int(num_samples), int(per_device_batch)
        self.world_size, self.rank, self.seed, self.shuffle = int(world_size), int(rank), int(seed), bool(shuffle)
        self.global_batch = self.per_device_batch * self.world_size
        self.batches_per_epoch = self.num_samples // self.global_batch
        if self.batches_per_epoch < 1:
            raise ValueError(f"the dataset has {num_samples} samples, fewer than one global micro-batch "
                             f"({per_device_batch} per process x {world_size} process(es) = {self.global_batch})")
        self.epoch, self.offset = 0, 0

    def set_position(self, position: int) -> None:
        """Start at global micro-batch ``position`` (counted from the start of training)."""
        self.epoch, self.offset = divmod(int(position), self.batches_per_epoch)

    def permutation(self, epoch: int) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.num_samples)
        g = torch.Generator().manual_seed(mix_seed(self.seed, epoch, 0x5A3))
        return torch.randperm(self.num_samples, generator=g).numpy()

    def global_indices(self, position: int) -> list[int]:
        """All samples of global micro-batch ``position`` (every rank's slices, in rank order)."""
        epoch, b = divmod(int(position), self.batches_per_epoch)
        perm = self.permutation(epoch)
        return perm[b * self.global_batch:(b + 1) * self.global_batch].tolist()

    def __iter__(self) -> Iterator[list[int]]:
        perm = self.permutation(self.epoch)
        lo = self.rank * self.per_device_batch
        for b in range(self.offset, self.batches_per_epoch):
            g = perm[b * self.global_batch:(b + 1) * self.global_batch]
            yield g[lo:lo + self.per_device_batch].tolist()

    def __len__(self) -> int:
        return self.batches_per_epoch - self.offset


class BatchStream:
    """An endless iterator of this rank's batches starting at a global position; tracks the position."""

    def __init__(self, dataset: Dataset, sampler: ShardedBatchSampler, *, num_workers: int = 0,
                 pin_memory: bool = False, prefetch_factor: int = 2, start: int = 0, timeout: float = 0.0):
        self.sampler = sampler
        kwargs: dict[str, Any] = {}
        if num_workers > 0:
            kwargs.update(persistent_workers=True, prefetch_factor=prefetch_factor, timeout=float(timeout))
        self.loader = DataLoader(dataset, batch_sampler=sampler, num_workers=num_workers, pin_memory=pin_memory,
                                 collate_fn=default_collate, **kwargs)
        self.position = int(start)
        self._it: Iterator | None = None

    def __iter__(self) -> BatchStream:
        return self

    def __next__(self) -> dict[str, Any]:
        while True:
            if self._it is None:
                self.sampler.set_position(self.position)
                self._it = iter(self.loader)
            try:
                batch = next(self._it)
            except StopIteration:
                self._it = None  # next epoch (position already points at its first batch)
                continue
            self.position += 1
            return batch

    def close(self) -> None:
        self._it = None
        # persistent workers end with the loader
        self.loader = None  # type: ignore[assignment]
