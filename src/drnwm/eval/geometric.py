"""Geometric metrics of generated frames: epipolar distance (ED) and Sampson error (SE).

Protocol (docs/masks.md). For a generated frame that should show the scene from `target_pose`,
given the real context frame taken at `context_pose`:
1. F comes from the COMMANDED motion: F = fundamental_from_se2(context_pose, target_pose, camera)
   (`f_source="pose"`, the default), or from RANSAC on matches between the real context frame and
   the real ground-truth target frame (`f_source="gt"`, for datasets without trustworthy
   intrinsics), or from RANSAC on the context <-> generated matches themselves (`f_source="self"`:
   only the internal two-view consistency of the generated frame; it cannot see a wrong motion).
2. Correspondences: matcher (SIFT by default) between the real context frame and the generated
   frame. ED = mean over matches of the distance of x_gen to F x_ctx (pixels); SE = mean of the
   paper's Sampson error (squared pixels). A frame that follows the commanded motion scores low.
3. Pairs with fewer than `min_matches` matches are counted (`n_insufficient`) and reported with
   `ok=False`, never silently dropped; the means are over the `ok` pairs.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from drnwm.geometry.epipolar import (
    epipolar_distance as _epipolar_distance,
    estimate_fundamental,
    fundamental_from_se2,
    fundamental_is_degenerate,
    sampson_error as _sampson_error,
)
from drnwm.matching import SiftMatcher


@dataclass
class PairGeometry:
    """Per-pair result: ED (px) and SE (px^2) means (NaN when not ok), medians, and match counts."""

    ed: float
    se: float
    ed_median: float
    se_median: float
    n_matches: int
    ok: bool
    reason: str = ""
    inlier_fraction: float = math.nan  # share of matches with ED <= inlier_px (the paper's 8 px figure)

    def to_dict(self) -> dict:
        return asdict(self)


def epipolar_distance(F: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """Per-correspondence ED: distance of x2 to F x1. (N, 2), (N, 2) -> (N,). See geometry.epipolar."""
    return _epipolar_distance(F, x1, x2)


def sampson_error(F: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """Per-correspondence SE (the paper's formula). (N, 2), (N, 2) -> (N,). See geometry.epipolar."""
    return _sampson_error(F, x1, x2)


def pair_geometry(F: torch.Tensor | None, x_ctx: torch.Tensor, x_gen: torch.Tensor, min_matches: int = 8,
                  reason_if_no_f: str = "no fundamental matrix", inlier_px: float = 8.0) -> PairGeometry:
    """ED/SE means of one pair from F (3, 3) and matches x_ctx (N, 2) <-> x_gen (N, 2)."""
    n = len(x_ctx)
    nan = math.nan
    if n < min_matches:
        return PairGeometry(nan, nan, nan, nan, n, False, f"{n} < {min_matches} matches")
    if fundamental_is_degenerate(F):
        return PairGeometry(nan, nan, nan, nan, n, False, reason_if_no_f)
    ed = epipolar_distance(F, x_ctx.double(), x_gen.double())
    se = sampson_error(F, x_ctx.double(), x_gen.double()).double()
    return PairGeometry(float(ed.mean()), float(se.mean()), float(ed.median()), float(se.median()), n, True,
                        inlier_fraction=float((ed <= inlier_px).double().mean()))


def frame_geometry(context_frame, generated_frame, matcher=None, camera=None, context_pose=None,
                   target_pose=None, f_source: str = "pose", gt_frame=None, min_matches: int = 8,
                   ransac_threshold: float = 3.0) -> PairGeometry:
    """ED/SE of one generated frame against the real context frame (protocol in the module doc)."""
    if matcher is None:
        matcher = SiftMatcher()
    x_ctx, x_gen, _ = matcher.match(context_frame, generated_frame)
    if f_source == "pose":
        if camera is None or context_pose is None or target_pose is None:
            raise ValueError("f_source='pose' needs camera, context_pose and target_pose")
        F = fundamental_from_se2(torch.as_tensor(context_pose, dtype=torch.float64),
                                 torch.as_tensor(target_pose, dtype=torch.float64), camera)
        return pair_geometry(F, x_ctx, x_gen, min_matches, "commanded motion is a pure rotation (F = 0)")
    if f_source == "gt":
        if gt_frame is None:
            raise ValueError("f_source='gt' needs gt_frame")
        a, b, _ = matcher.match(context_frame, gt_frame)
        F, _ = estimate_fundamental(a, b, threshold=ransac_threshold, min_matches=min_matches)
        return pair_geometry(F, x_ctx, x_gen, min_matches, "RANSAC found no F for context <-> ground truth")
    if f_source == "self":
        F, _ = estimate_fundamental(x_ctx, x_gen, threshold=ransac_threshold, min_matches=min_matches)
        return pair_geometry(F, x_ctx, x_gen, min_matches, "RANSAC found no F for context <-> generated")
    raise ValueError(f"f_source must be 'pose', 'gt' or 'self', got {f_source!r}")


def geometric_metrics(context_frames, generated_frames, matcher=None, camera=None, context_poses=None,
                      target_poses=None, f_source: str = "pose", gt_frames=None, min_matches: int = 8) -> dict:
    """Aggregate over pairs. Frames: sequences (or (B, 3, H, W) tensors) of equal length; poses (B, 3).

    -> {"ed": mean of per-pair ED over ok pairs, "se": same for SE, "ed_median"/"se_median": means of
        the per-pair medians, "inlier_fraction": mean share of matches within 8 px, "n_pairs", "n_ok",
        "n_insufficient", "f_source", "pairs": [PairGeometry.to_dict(), ...]}.
    """
    if matcher is None:
        matcher = SiftMatcher()
    pairs = []
    for i in range(len(generated_frames)):
        pairs.append(frame_geometry(
            context_frames[i], generated_frames[i], matcher, camera,
            None if context_poses is None else context_poses[i],
            None if target_poses is None else target_poses[i], f_source,
            None if gt_frames is None else gt_frames[i], min_matches))
    ok = [p for p in pairs if p.ok]
    mean = lambda xs: float(sum(xs) / len(xs)) if xs else math.nan  # noqa: E731
    return {"ed": mean([p.ed for p in ok]), "se": mean([p.se for p in ok]),
            "ed_median": mean([p.ed_median for p in ok]), "se_median": mean([p.se_median for p in ok]),
            "inlier_fraction": mean([p.inlier_fraction for p in ok]), "n_pairs": len(pairs),
            "n_ok": len(ok), "n_insufficient": len(pairs) - len(ok), "f_source": f_source,
            "pairs": [p.to_dict() for p in pairs]}
