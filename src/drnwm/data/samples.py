"""torch Datasets of training samples (dicts of tensors; keys as in docs/architecture.md).

Indices (T frames, context N, all within [0, T-1]):
- OneShotSamples (NWM): current time t in [N-1, T-end_margin); context t-N+1..t; G goal offsets
  uniform in [max(-max_offset, -t), min(max_offset, T-t-1)]; action = pose of goal in frame t.
- AnchorSamples: context as above, one target t+k, k uniform in [1, max_jump] (or from `jumps`).
- ChunkSamples: chunk start c in [N-1, T-1-(K+1)s]; context c-N+1..c; goals c+s..c+Ks;
  future anchor c+(K+1)s (interval I = (K+1)s); forward actions in the frame of c, inverse actions
  in the frame of the future anchor.
Randomness comes from a per-item generator seeded by (seed, epoch, index), so DDP ranks and
resumed runs draw the same samples; call `set_epoch(e)` each epoch. `collate_dicts` batches them.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from drnwm.data.actions import REL_T_SCALE, model_inputs
from drnwm.data.gnm import GNMDataset
from drnwm.data.sample_index import build_sample_index
from drnwm.errors import ConfigError
from drnwm.geometry.se2 import relative_pose


class _SampleBase(Dataset):
    kind = "base"

    def __init__(
        self,
        dataset: GNMDataset,
        split: str | None = None,
        trajectories: Sequence[str] | None = None,
        context_size: int | None = None,
        seed: int = 0,
        latents=None,
        cache_dir: str | os.PathLike | None = None,
        use_cache: bool = True,
        rel_t_scale: float = REL_T_SCALE,
    ):
        self.dataset = dataset
        self.rel_t_scale = float(rel_t_scale)
        self.context_size = int(context_size or dataset.config.context_size)
        if self.context_size < 1:
            raise ConfigError(f"context_size must be >= 1, got {self.context_size}")
        self.seed, self.epoch = int(seed), 0
        self.latents = latents  # LatentCache or None
        if latents is not None and hasattr(latents, "check_compatible"):
            latents.check_compatible(dataset)
        trajs = list(trajectories) if trajectories is not None else dataset.trajectories(split)
        self.spacing = float(dataset.config.metric_waypoint_spacing)
        self.samples, self.lengths = build_sample_index(
            dataset, trajs, {"kind": self.kind, **self._settings()}, self._valid_range, cache_dir, use_cache
        )

    # subclasses: settings that change the index, the valid [start, stop) of the current time
    def _settings(self) -> dict:
        return {"context_size": self.context_size}

    def _valid_range(self, T: int) -> tuple[int, int]:
        raise NotImplementedError

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, int(index)]))

    def __len__(self) -> int:
        return len(self.samples)

    def _frames(self, traj: str, idx: list[int]) -> torch.Tensor:
        src = self.latents if self.latents is not None else self.dataset
        return src.frames(traj, idx)

    def _context_idx(self, t: int) -> list[int]:
        return list(range(t - self.context_size + 1, t + 1))

    def _item(self, traj: str, t: int, offsets: list[int]) -> dict:
        """Context ending at t and targets at t + offsets, with actions relative to frame t."""
        poses = self.dataset.poses(traj)
        ctx = self._context_idx(t)
        tgt = [t + o for o in offsets]
        frames = self._frames(traj, ctx + tgt)
        rel = relative_pose(poses[t].expand(len(tgt), 3), poses[tgt])
        actions, rel_t = model_inputs(rel, offsets, self.spacing, self.rel_t_scale)
        return {
            "context": frames[: len(ctx)],
            "targets": frames[len(ctx):],
            "actions": actions,
            "rel_t": rel_t,
            "context_idx": torch.tensor(ctx, dtype=torch.long),
            "target_idx": torch.tensor(tgt, dtype=torch.long),
            "traj": traj,
        }


class _EndMarginSamples(_SampleBase):
    """Current times t in [N-1, T-end_margin): the samples need `end_margin` frames after t."""

    end_margin: int

    def _settings(self) -> dict:
        return {**super()._settings(), "end_margin": self.end_margin}

    def _valid_range(self, T: int) -> tuple[int, int]:
        return self.context_size - 1, T - self.end_margin


class OneShotSamples(_EndMarginSamples):
    """NWM training samples: N context frames ending at t, G goals at offsets in [-64, 64]."""

    kind = "oneshot"

    def __init__(self, dataset: GNMDataset, *, num_goals: int = 4, max_offset: int = 64, end_margin: int = 64,
                 goal_offsets: str = "uniform", short_goal_max: int = 4, short_goal_share: float = 0.4,
                 anchor_interval: int = 4, anchor_goal_share: float = 0.35, **kw):
        self.num_goals, self.max_offset, self.end_margin = int(num_goals), int(max_offset), int(end_margin)
        if goal_offsets not in ("uniform", "mixed"):
            raise ConfigError(f"goal_offsets must be uniform or mixed, got {goal_offsets!r}")
        self.goal_offsets = goal_offsets
        self.short_goal_max, self.short_goal_share = int(short_goal_max), float(short_goal_share)
        self.anchor_interval, self.anchor_goal_share = int(anchor_interval), float(anchor_goal_share)
        super().__init__(dataset, **kw)

    def __getitem__(self, index: int) -> dict:
        traj, t = self.samples[index]
        T = self.lengths[traj]
        lo, hi = max(-self.max_offset, -t), min(self.max_offset, T - t - 1)
        rng = self.rng(index)
        offsets = rng.integers(lo, hi + 1, size=self.num_goals)
        if self.goal_offsets == "mixed":
            # short offsets and multiples of the anchor interval, where the rollouts query the model
            u = rng.random(self.num_goals)
            short = rng.integers(1, self.short_goal_max + 1, size=self.num_goals)
            multiple = self.anchor_interval * rng.integers(1, 5, size=self.num_goals)
            offsets = np.where(u < self.short_goal_share, short,
                               np.where(u < self.short_goal_share + self.anchor_goal_share, multiple, offsets))
            offsets = np.clip(offsets, lo, hi)
        return self._item(traj, t, offsets.tolist())


class AnchorSamples(_EndMarginSamples):
    """One jump from the N observations ending at t to frame t + k, k in [1, max_jump] (or `jumps`)."""

    kind = "anchor"

    def __init__(self, dataset: GNMDataset, *, max_jump: int = 64, jumps: Sequence[int] | None = None,
                 end_margin: int | None = None, **kw):
        self.jumps = sorted(int(j) for j in jumps) if jumps else list(range(1, int(max_jump) + 1))
        if self.jumps[0] < 1:
            raise ConfigError(f"anchor jumps must be >= 1, got {self.jumps}")
        self.max_jump = self.jumps[-1]
        # Default: every t has every jump available, so k stays uniform near trajectory ends.
        self.end_margin = self.max_jump if end_margin is None else max(1, int(end_margin))
        super().__init__(dataset, **kw)


    def __getitem__(self, index: int) -> dict:
        traj, t = self.samples[index]
        allowed = [j for j in self.jumps if t + j <= self.lengths[traj] - 1] or [self.lengths[traj] - 1 - t]
        k = int(self.rng(index).choice(allowed))
        return self._item(traj, t, [k])


class ChunkSamples(_SampleBase):
    """Past context ending at the chunk start c, K goals c+s..c+Ks, future anchor c+(K+1)s."""

    kind = "chunk"

    def __init__(self, dataset: GNMDataset, *, chunk_size: int = 3, strides: Sequence[int] = (1,), **kw):
        self.chunk_size = int(chunk_size)
        self.strides = sorted(int(s) for s in strides)
        if self.chunk_size < 1 or not self.strides or self.strides[0] < 1:
            raise ConfigError(f"chunk_size and strides must be >= 1, got {chunk_size}, {list(strides)}")
        super().__init__(dataset, **kw)

    def _settings(self) -> dict:
        return {**super()._settings(), "chunk_size": self.chunk_size, "max_stride": self.strides[-1]}

    def _valid_range(self, T: int) -> tuple[int, int]:
        # the future anchor c + (K+1) * max_stride must be <= T - 1
        return self.context_size - 1, T - (self.chunk_size + 1) * self.strides[-1]

    def __getitem__(self, index: int) -> dict:
        traj, c = self.samples[index]
        s = int(self.rng(index).choice(self.strides)) if len(self.strides) > 1 else self.strides[0]
        K = self.chunk_size
        poses = self.dataset.poses(traj)
        ctx = self._context_idx(c)
        tgt = [c + s * j for j in range(1, K + 1)]
        fut = c + s * (K + 1)
        frames = self._frames(traj, ctx + tgt + [fut])
        p_tgt = poses[tgt]
        fwd = relative_pose(poses[c].expand(K, 3), p_tgt)
        inv = relative_pose(poses[fut].expand(K, 3), p_tgt)
        actions, rel_t = model_inputs(fwd, [g - c for g in tgt], self.spacing, self.rel_t_scale)
        actions_inv, rel_t_future = model_inputs(inv, [g - fut for g in tgt], self.spacing, self.rel_t_scale)
        return {
            "context": frames[: len(ctx)],
            "targets": frames[len(ctx): len(ctx) + K],
            "future": frames[-1],
            "actions": actions,
            "actions_inv": actions_inv,
            "rel_t": rel_t,
            "rel_t_future": rel_t_future,
            "context_idx": torch.tensor(ctx, dtype=torch.long),
            "target_idx": torch.tensor(tgt, dtype=torch.long),
            "future_idx": torch.tensor(fut, dtype=torch.long),
            "poses_context": poses[ctx].clone(),
            "poses_targets": p_tgt.clone(),
            "pose_future": poses[fut].clone(),
            "traj": traj,
        }


def collate_dicts(items: list[dict]) -> dict:
    """default_collate for tensors; strings (trajectory names) stay lists."""
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = vals if isinstance(vals[0], str) else default_collate(vals)
    return out
