"""The masks of one chunk: match -> per-goal triplet masks -> temporal smoothing, in one place.

Training (`masks.samples.MaskedChunks`, masks.source "poses" and "cache") and inference
(`rollout.inference_masks.chunk_masks_from_poses`) both call `chunk_masks` / `smooth_chunk`, so
the masks a model is trained with and the masks it is run with are built by the same code.

Chunk: p = the last past-context frame, goals g_1..g_K, f = the future anchor. F_{p->g}, F_{f->g},
F_{p->f} come from the SE(2) poses and the camera (source "poses"); the correspondences x_p <-> x_f
from matching p with f once per chunk (shared by its K goals), kept within `cfg.ransac_threshold`
px of the pose line F_{p->f}. The K masks are then smoothed in time (cfg.alpha, cfg.tau_temp).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from drnwm.masks.epipolar import MaskConfig, build_triplet_masks, smooth_chunk_masks
from drnwm.matching import DenseFlowMatcher, KLTMatcher, Matcher, SiftMatcher


def matcher_for(cfg: MaskConfig) -> Matcher:
    """The matcher of `cfg.matcher` at `cfg.match_upscale` (no extra filters, as training always used)."""
    if cfg.matcher == "klt":
        return KLTMatcher(upscale=cfg.match_upscale)
    if cfg.matcher == "dense":
        return DenseFlowMatcher(upscale=cfg.match_upscale)
    return SiftMatcher(upscale=cfg.match_upscale)


@dataclass
class ChunkMasks:
    """mask_past, mask_future (K, L, L) bool, smoothed, rows = source tokens, columns = goal tokens;
    reliability (K,) float32 (r_triplet per goal); gated (K,) bool (True: that goal's raw masks were
    all True because r_triplet < tau_rel)."""

    mask_past: torch.Tensor
    mask_future: torch.Tensor
    reliability: torch.Tensor
    gated: torch.Tensor

    @property
    def num_gated(self) -> int:
        return int(self.gated.sum())

    def __len__(self) -> int:
        return int(self.gated.numel())


def smooth_chunk(past: list[torch.Tensor], future: list[torch.Tensor], reliability, cfg: MaskConfig,
                 gated=None) -> ChunkMasks:
    """K unsmoothed per-goal masks (each (L, L)) -> ChunkMasks (EMA alpha, threshold tau_temp).
    `gated` defaults to reliability < cfg.tau_rel (what `build_triplet_masks` decides)."""
    rel = torch.as_tensor(reliability, dtype=torch.float32).reshape(-1)
    gated = rel < cfg.tau_rel if gated is None else torch.as_tensor(gated, dtype=torch.bool).reshape(-1)
    return ChunkMasks(smooth_chunk_masks(torch.stack(past), cfg.alpha, cfg.tau_temp),
                      smooth_chunk_masks(torch.stack(future), cfg.alpha, cfg.tau_temp), rel, gated)


def chunk_masks(img_p, img_f, camera, pose_p, goal_poses, pose_f, cfg: MaskConfig, matcher,
                pf_matches=None) -> ChunkMasks:
    """Masks of one chunk from poses (source "poses", the training default and the inference path).

    img_p, img_f: uint8 (H, W, 3) or float (3, H, W) in [-1, 1], at cfg.image_size; camera: the
    camera of those images; pose_p, pose_f (3,), goal_poses (K, 3) SE(2) world poses (x, y, yaw);
    matcher: a `drnwm.matching.Matcher`; pf_matches: (x_p, x_f) (N, 2) correspondences to use
    instead of matching p with f (the exact-correspondence upper bound). -> ChunkMasks, K = len(goal_poses).
    """
    pf = tuple(pf_matches) if pf_matches is not None else matcher.match(img_p, img_f)[:2]
    past, fut, rel, gated = [], [], [], []
    for pose_g in goal_poses:
        tm = build_triplet_masks(img_p, None, img_f, source="poses", matcher=matcher, camera=camera,
                                 pose_p=pose_p, pose_g=pose_g, pose_f=pose_f, cfg=cfg, pf_matches=pf)
        past.append(tm.M_past), fut.append(tm.M_fut), rel.append(tm.reliability), gated.append(tm.gated)
    return smooth_chunk(past, fut, rel, cfg, gated)


GATED_WARN_SHARE = 0.9  # more gated triplets than this: the masks are effectively off (warned)


@dataclass
class GateStats:
    """How many triplets a run's mask builder gated off (r_triplet < tau_rel: masks all True).

    restricting = ungated triplets whose mask has at least one row that is not all True.
    by_anchor = {anchor frame index: [triplets, gated]} when `add` is told the chunk's anchor frame:
    in an anchor-guided rollout every anchor is made in one jump from the observations, so the index
    is that jump, and the breakdown shows whether the far (blurrier) anchors are the ones gated."""

    triplets: int = 0
    gated: int = 0
    restricting: int = 0
    by_anchor: dict[int, list[int]] = field(default_factory=dict)

    def add(self, cm: ChunkMasks, anchor_frame: int | None = None) -> None:
        self.triplets += len(cm)
        self.gated += cm.num_gated
        if anchor_frame is not None:
            self.count_anchor(anchor_frame, len(cm), cm.num_gated)
        self.restricting += sum(int(not g and bool((~m).any())) for g, m in zip(cm.gated.tolist(), cm.mask_past))

    def count_anchor(self, anchor_frame: int, triplets: int, gated: int) -> None:
        counts = self.by_anchor.setdefault(int(anchor_frame), [0, 0])
        counts[0] += triplets
        counts[1] += gated

    @property
    def gated_share(self) -> float | None:
        return self.gated / self.triplets if self.triplets else None

    def note(self) -> str:
        """"masks requested, gated off in N% of M triplets ..." (+ a warning above 90 %)."""
        if not self.triplets:
            return "masks requested, but no chunk was generated (no triplet built)"
        s = self.gated_share
        text = (f"masks requested, gated off in {100 * s:.0f}% of {self.triplets} triplets "
                f"({self.gated} with r_triplet < tau_rel: full attention there); "
                f"{100 * self.restricting / self.triplets:.0f}% restrict attention")
        if s > GATED_WARN_SHARE:
            text += f" - WARNING: more than {100 * GATED_WARN_SHARE:.0f}% gated, the masks are effectively off"
        return text

    def to_dict(self) -> dict:
        share = self.gated_share
        return {"requested": True, "triplets": self.triplets, "gated": self.gated, "gated_share": share,
                "restricting": self.restricting, "warn": bool(share is not None and share > GATED_WARN_SHARE),
                "note": self.note(),
                "by_anchor_frame": {str(f): {"triplets": t, "gated": g} for f, (t, g) in sorted(self.by_anchor.items())}}
