"""Bidirectional epipolar masks at inference (design.md, source "poses").

For a chunk request: p = the last past-context frame, f = the generated future anchor, g = each
target. F_{p->g}, F_{f->g} come from the commanded world poses and the camera; correspondences
x_p <-> x_f from matching p with the generated anchor (once per chunk, shared by its K goals).
The K masks of a chunk are then smoothed in time (alpha 0.6, threshold 0.5), as in training. The
settings (variant, gating thresholds, smoothing) are the checkpoint's training settings when the world
model has them (`ModelWorldModel.mask_config`), else MaskConfig's defaults; image size and token grid
are always the model's.
"""

from __future__ import annotations

import dataclasses

import torch


def chunk_masks_from_poses(world_model, reqs) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (mask_past, mask_future), each (B, K, L, L) bool, rows = source tokens, cols = goal."""
    from drnwm.masks import MaskConfig, build_triplet_masks, smooth_chunk_masks

    model = world_model.model
    grid = model.cfg.input_size // model.cfg.patch_size
    H, W = world_model.image_size
    base = getattr(world_model, "mask_config", None) or MaskConfig()
    cfg = dataclasses.replace(base, image_size=(H, W), grid=(grid, grid))
    if world_model.matcher is None:
        from drnwm.matching import SiftMatcher

        world_model.matcher = SiftMatcher()
    matcher = world_model.matcher
    past, fut = [], []
    for r in reqs:
        if r.context_poses is None or r.target_poses is None or r.future_pose is None:
            raise NotImplementedError("no epipolar masks at inference: requests carry no world poses")
        img_p, img_f = r.context[-1], r.future
        pf = matcher.match(img_p, img_f)[:2]
        mp, mf = [], []
        for k in range(r.num_targets):
            tm = build_triplet_masks(img_p, None, img_f, source="poses", matcher=matcher, camera=world_model.camera,
                                     pose_p=r.context_poses[-1], pose_g=r.target_poses[k], pose_f=r.future_pose,
                                     cfg=cfg, pf_matches=pf)
            mp.append(tm.M_past)
            mf.append(tm.M_fut)
        past.append(smooth_chunk_masks(torch.stack(mp), cfg.alpha, cfg.tau_temp))
        fut.append(smooth_chunk_masks(torch.stack(mf), cfg.alpha, cfg.tau_temp))
    dev = world_model.device
    return torch.stack(past).to(dev), torch.stack(fut).to(dev)
