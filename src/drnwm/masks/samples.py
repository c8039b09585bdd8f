"""Chunk samples with their epipolar masks: what the acdit recipe trains on with model.use_mask,
and what the anchor probe evaluates with.

The masks come from `drnwm.masks.chunk` (`chunk_masks` / `smooth_chunk`), the builder inference uses
too, so a model is trained and run with masks made by the same code.
"""

from __future__ import annotations

import dataclasses

from torch.utils.data import Dataset

from drnwm.errors import ConfigError
from drnwm.masks.chunk import chunk_masks, matcher_for, smooth_chunk


class MaskedChunks(Dataset):
    """ChunkSamples + `mask_past`, `mask_future` (K, L, L) bool (+ `mask_reliability` (K,)).

    source "poses": `drnwm.masks.chunk.chunk_masks`, the builder inference uses too: F from the SE(2)
    poses and the dataset camera, x_p <-> x_f from the mask config's matcher (masks.matcher at
    masks.match_upscale) on the past frame and the future anchor, then temporal smoothing.
    source "exact": as "poses", with x_p <-> x_f the synthetic world's exact correspondences from its
    depth (`drnwm.synthetic.geometry.ExactCorrespondences`): PRIVILEGED, the masks' upper bound.
    source "cache": read from a MaskCache (built by `drnwm masks build`), smoothed the same way.
    """

    def __init__(self, chunks, mask_cfg, source: str, cache=None, smooth=(0.6, 0.5)):
        self.chunks, self.mask_cfg, self.source, self.cache, self.smooth = chunks, mask_cfg, source, cache, smooth
        self._matcher = None
        self._exact = None
        if source in ("poses", "exact") and chunks.dataset.camera is None:
            raise ConfigError(f"masks.source={source} needs a camera (camera.json); use masks.source=cache")
        if source == "exact":
            from drnwm.synthetic.geometry import ExactCorrespondences  # the synthetic world only

            self._exact = ExactCorrespondences(chunks.dataset.root, camera=chunks.dataset.camera)

    def __len__(self) -> int:
        return len(self.chunks)

    def set_epoch(self, epoch: int) -> None:
        self.chunks.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict:
        item = self.chunks[index]
        traj, c = item["traj"], int(item["context_idx"][-1])
        goals, fut = item["target_idx"].tolist(), int(item["future_idx"])
        alpha, thr = self.smooth
        cfg = self.mask_cfg if (self.mask_cfg.alpha, self.mask_cfg.tau_temp) == (alpha, thr) else \
            dataclasses.replace(self.mask_cfg, alpha=alpha, tau_temp=thr)
        if self.source == "cache":
            past_list, fut_list, rel = [], [], []
            for g in goals:
                mp, mf, r = self.cache.get(traj, c, g)
                past_list.append(mp), fut_list.append(mf), rel.append(r)
            cfg = dataclasses.replace(cfg, tau_rel=self.cache.mask_config.tau_rel)
            cm = smooth_chunk(past_list, fut_list, rel, cfg)
        else:
            if self._matcher is None:
                self._matcher = matcher_for(self.mask_cfg)
            ds = self.chunks.dataset
            poses = ds.poses(traj)
            pf = self._exact(poses[c], poses[fut]) if self._exact is not None else None
            cm = chunk_masks(ds.frame(traj, c), ds.frame(traj, fut), ds.camera, poses[c], poses[goals], poses[fut],
                             cfg, self._matcher, pf_matches=pf)
        item["mask_past"], item["mask_future"] = cm.mask_past, cm.mask_future
        item["mask_reliability"] = cm.reliability
        item["mask_gated"] = cm.gated
        return item
