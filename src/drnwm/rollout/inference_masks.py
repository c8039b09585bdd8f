"""Bidirectional epipolar masks at inference (design.md, source "poses").

For a chunk request: p = the last past-context frame, f = the generated future anchor, g = each
target. `drnwm.masks.chunk.chunk_masks` builds them, the same function training uses: F_{p->g},
F_{f->g} from the commanded world poses and the camera; correspondences x_p <-> x_f from matching p
with the generated anchor (once per chunk, shared by its K goals); the K masks smoothed in time.
With `world_model.exact_correspondences` set (`drnwm.synthetic.geometry.ExactCorrespondences`,
`drnwm eval --mask-correspondences exact`) the correspondences are the exact ones of the true poses
and the world's depth instead: privileged 3-D information, the masks' upper bound, never a
paper-like row.
The settings (variant, gating thresholds, smoothing, matcher) are the checkpoint's training settings
when the world model has them (`ModelWorldModel.mask_config`), else MaskConfig's defaults; image
size and token grid are always the model's.
"""

from __future__ import annotations

import dataclasses

import torch

from drnwm.masks import MaskConfig
from drnwm.masks.chunk import GateStats, chunk_masks, matcher_for


def chunk_masks_from_poses(world_model, reqs) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (mask_past, mask_future), each (B, K, L, L) bool, rows = source tokens, cols = goal."""
    model = world_model.model
    grid = model.cfg.input_size // model.cfg.patch_size
    H, W = world_model.image_size
    base = getattr(world_model, "mask_config", None) or MaskConfig()
    cfg = dataclasses.replace(base, image_size=(H, W), grid=(grid, grid))
    if world_model.matcher is None:
        world_model.matcher = matcher_for(cfg)
    stats = gate_stats(world_model)
    past, fut = [], []
    exact = getattr(world_model, "exact_correspondences", None)  # the labelled upper bound, or None
    for r in reqs:
        if r.context_poses is None or r.target_poses is None or r.future_pose is None:
            raise NotImplementedError("no epipolar masks at inference: requests carry no world poses")
        pf = exact(r.context_poses[-1], r.future_pose) if exact is not None else None
        cm = chunk_masks(r.context[-1], r.future, world_model.camera, r.context_poses[-1], r.target_poses,
                         r.future_pose, cfg, world_model.matcher, pf_matches=pf)
        past.append(cm.mask_past)
        fut.append(cm.mask_future)
        stats.add(cm, anchor_frame=r.meta.get("future"))
    _update_note(world_model, stats)
    dev = world_model.device
    return torch.stack(past).to(dev), torch.stack(fut).to(dev)


def gate_stats(world_model):
    """The world model's running `drnwm.masks.chunk.GateStats` (created on first use)."""
    stats = getattr(world_model, "mask_stats", None)
    if stats is None:
        stats = GateStats()
        world_model.mask_stats = stats
    return stats


def _update_note(world_model, stats) -> None:
    """Keep one "masks requested, gated off in N%" line in world_model.notes, updated in place."""
    notes = getattr(world_model, "notes", None)
    if notes is None:
        return
    notes[:] = [n for n in notes if not n.startswith("masks requested")] + [stats.note()]


def reset_gate_stats(world_model) -> None:
    """Start counting afresh (a new evaluation run on the same world model)."""
    if getattr(world_model, "mask_stats", None) is not None:
        world_model.mask_stats = GateStats()
    notes = getattr(world_model, "notes", None)
    if notes is not None:
        notes[:] = [n for n in notes if not n.startswith("masks requested")]


def mask_gating(world_model) -> dict | None:
    """The run's gated share for results.json / reports: None when the world model does not use
    masks; else `GateStats.to_dict()` (requested, triplets, gated, gated_share, restricting, warn, note)."""
    if not getattr(world_model, "use_masks", False) and getattr(world_model, "mask_stats", None) is None:
        return None
    return (getattr(world_model, "mask_stats", None) or GateStats()).to_dict()
