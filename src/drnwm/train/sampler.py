"""Data order that is a pure function of (seed, step): exact resume and DDP == one process.

Every epoch is a seeded permutation of the dataset (torch's `DistributedSampler`, so each rank
takes every world_size-th index). Step s of an epoch uses the global slice
perm[s * B : (s + 1) * B] (B = global batch), which rank r reads as its interleaved share, so the
union over ranks of a step's samples does not depend on the number of processes. Resuming at step
s skips straight to it; nothing about the data order needs saving but the step.
"""

from __future__ import annotations

from typing import Iterator

import torch
from torch.utils.data import Dataset, DistributedSampler, Sampler


class ResumableBatchSampler(Sampler[list[int]]):
    """Yields this rank's micro-batches (lists of dataset indices) from optimiser step `start_step`.

    Each optimiser step is `grad_accum` micro-batches of `micro_batch` indices per rank.
    """

    def __init__(self, dataset_len: int, global_batch: int, world_size: int, rank: int, seed: int,
                 start_step: int = 0, grad_accum: int = 1, total_steps: int | None = None):
        if global_batch % (world_size * grad_accum):
            raise ValueError(f"global batch {global_batch} is not divisible by world_size * grad_accum "
                             f"= {world_size} * {grad_accum}")
        self.n, self.B, self.world, self.rank = dataset_len, global_batch, world_size, rank
        self.seed, self.start_step, self.accum, self.total = seed, start_step, grad_accum, total_steps
        self.micro = global_batch // (world_size * grad_accum)
        self.steps_per_epoch = dataset_len // global_batch
        if self.steps_per_epoch == 0:
            raise ValueError(f"the dataset has {dataset_len} samples, fewer than one global batch ({global_batch})")

    def epoch_indices(self, epoch: int) -> list[int]:
        """This rank's share of the epoch's permutation, in order (perm[rank::world])."""
        ds = _Sized(self.n)
        sampler = DistributedSampler(ds, num_replicas=self.world, rank=self.rank, shuffle=True,
                                     seed=self.seed, drop_last=True)
        sampler.set_epoch(epoch)
        return list(sampler)

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        per_step = self.B // self.world  # this rank's samples per optimiser step
        while self.total is None or step < self.total:
            epoch, s = divmod(step, self.steps_per_epoch)
            mine = self.epoch_indices(epoch)
            while s < self.steps_per_epoch and (self.total is None or step < self.total):
                chunk = mine[s * per_step:(s + 1) * per_step]
                for a in range(self.accum):
                    yield [epoch * self.n + i for i in chunk[a * self.micro:(a + 1) * self.micro]]
                s += 1
                step += 1

    def __len__(self) -> int:
        if self.total is None:
            raise TypeError("infinite sampler")
        return (self.total - self.start_step) * self.accum


class KeyedSamples(Dataset):
    """Wraps a sample dataset: index `epoch * n + i` returns item i plus `sample_key` (that index),
    which the recipes use to seed each sample's diffusion noise and timestep, so a sample gets the
    same noise whichever rank or micro-batch it lands in."""

    def __init__(self, samples: Dataset):
        self.samples = samples
        self.n = len(samples)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key: int) -> dict:
        epoch, i = divmod(int(key), self.n)
        if hasattr(self.samples, "set_epoch"):  # the samples' own draws (goal offsets) per epoch
            self.samples.set_epoch(epoch)
        item = dict(self.samples[i])
        item["sample_key"] = torch.tensor(key, dtype=torch.int64)
        return item


class _Sized:
    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n


def per_sample_generators(keys: torch.Tensor, seed: int, salt: int = 0) -> list[torch.Generator]:
    """One CPU generator per sample, seeded from (seed, sample key, salt)."""
    return [torch.Generator().manual_seed(_mix(seed, int(k), salt)) for k in keys.tolist()]


def per_sample_randn(keys: torch.Tensor, shape: tuple, seed: int, salt: int = 0) -> torch.Tensor:
    """(B, *shape) standard normal noise; row b depends only on (seed, keys[b], salt)."""
    gens = per_sample_generators(keys, seed, salt)
    return torch.stack([torch.randn(shape, generator=g) for g in gens])


def per_sample_randint(keys: torch.Tensor, high: int, seed: int, salt: int = 0) -> torch.Tensor:
    """(B,) integers in [0, high); entry b depends only on (seed, keys[b], salt)."""
    gens = per_sample_generators(keys, seed, salt)
    return torch.cat([torch.randint(high, (1,), generator=g) for g in gens])


def _mix(seed: int, key: int, salt: int) -> int:
    # splitmix64-style mixing so that nearby keys give unrelated streams.
    x = (seed * 0x9E3779B97F4A7C15 + key * 0xBF58476D1CE4E5B9 + salt * 0x94D049BB133111EB) & (2**64 - 1)
    x ^= x >> 31
    x = (x * 0xBF58476D1CE4E5B9) & (2**64 - 1)
    x ^= x >> 27
    return x & (2**63 - 1)
