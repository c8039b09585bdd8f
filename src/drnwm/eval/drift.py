"""Geometric drift of one generated frame: ED / SE against the commanded motion, and (synthetic
world only) the ground-truth reprojection error of true 3-D points.

Reference frame. Both measures compare a generated frame at horizon h with a *reference* image
whose pose is known: by default the last observed frame (index 0, a real image). The fundamental
matrix comes from the commanded SE(2) poses (reference pose -> commanded pose of the generated
frame) and the camera, F = K^-T [t]x R K^-1 (`drnwm.geometry.epipolar.fundamental_from_se2`).

- ED / SE: SIFT matches (reference -> generated), then the mean epipolar distance (px) and mean
  Sampson error (px^2) of those matches under F (the paper's appendix formulas, computed by
  `drnwm.eval.geometric.pair_geometry`, the geometry module's protocol with
  f_source="pose"). A generated frame that does not follow the commanded motion puts its
  matches off their epipolar lines.
- GT reprojection error (synthetic world): the reference keypoints are lifted to 3-D with the
  world's TRUE depth, projected into the commanded view (dropping points that leave the image or
  are occluded there, using the true depth at the commanded pose), and compared with where the
  matcher found them in the generated frame: median pixel distance. No learned model and no
  estimated geometry are involved; it is 0 for the true frame up to keypoint localisation.
Small frames are upscaled (bicubic) before SIFT so that 64 px images still give keypoints; the
keypoints are mapped back to the original pixel grid (pixel centres at integers).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from drnwm.eval.geometric import pair_geometry
from drnwm.geometry.camera import Camera, backproject, project_points
from drnwm.geometry.epipolar import fundamental_from_se2
from drnwm.matching.sift import SiftMatcher


def _default_matcher():
    return SiftMatcher(ratio=0.8, mutual=True)


def match_upscaled(matcher, img_a: torch.Tensor, img_b: torch.Tensor, min_side: int = 256
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Match two (3, H, W) images in [-1, 1]; upscale first when smaller than `min_side`.

    Returns kpts_a (M, 2), kpts_b (M, 2) float64 pixels in the ORIGINAL images.
    """
    h, w = img_a.shape[-2:]
    s = max(1.0, min_side / min(h, w))
    if s > 1.0:
        size = (int(round(h * s)), int(round(w * s)))
        a = F.interpolate(img_a[None].float(), size=size, mode="bicubic", align_corners=False)[0].clamp(-1, 1)
        b = F.interpolate(img_b[None].float(), size=size, mode="bicubic", align_corners=False)[0].clamp(-1, 1)
    else:
        a, b = img_a, img_b
    ka, kb, _ = matcher.match(a, b)
    sx, sy = a.shape[-1] / w, a.shape[-2] / h
    to_orig = lambda k: torch.stack([(k[:, 0] + 0.5) / sx - 0.5, (k[:, 1] + 0.5) / sy - 0.5], -1)  # noqa: E731
    return to_orig(ka.double()), to_orig(kb.double())


def epipolar_errors(ref_image: torch.Tensor, gen_image: torch.Tensor, ref_pose: torch.Tensor,
                    gen_pose: torch.Tensor, camera: Camera, matcher=None, min_matches: int = 8,
                    matches: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
    """ED and SE of one generated frame against the commanded motion.

    ref_image, gen_image (3, H, W) in [-1, 1]; ref_pose, gen_pose (3,) world SE(2) poses; camera
    for (H, W); matches: precomputed `match_upscaled(ref_image, gen_image)` to reuse.
    Returns {"ed", "se": means over the matches (px, px^2), "ed_median", "se_median": their medians,
    "epi_inliers": the share of matches within 8 px of their commanded epipolar line, "n_matches": M,
    "matched": 1.0 when M >= min_matches else 0.0}; every figure but n_matches / matched is NaN when
    M < min_matches. The matches are the matcher's own (ratio test, mutual check), never filtered
    by the F that scores them, so a frame that follows a wrong motion cannot score well.
    """
    ka, kb = matches if matches is not None else match_upscaled(matcher or _default_matcher(), ref_image, gen_image)
    Fm = fundamental_from_se2(ref_pose.double(), gen_pose.double(), camera)
    g = pair_geometry(Fm, ka, kb, min_matches)
    return {"ed": g.ed, "se": g.se, "ed_median": g.ed_median, "se_median": g.se_median,
            "epi_inliers": g.inlier_fraction, "n_matches": g.n_matches, "matched": float(g.n_matches >= min_matches)}


def _lookup(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Nearest-pixel depth (P,) at uv (P, 2); +inf outside the image."""
    h, w = depth.shape
    col = torch.round(uv[:, 0]).long()
    row = torch.round(uv[:, 1]).long()
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = torch.full((uv.shape[0],), math.inf, dtype=torch.float64)
    out[inside] = depth[row[inside], col[inside]].double()
    return out


def gt_reprojection_error(ref_image: torch.Tensor, ref_depth: torch.Tensor, gen_image: torch.Tensor,
                          ref_pose: torch.Tensor, gen_pose: torch.Tensor, camera: Camera,
                          gen_true_depth: torch.Tensor | None = None, matcher=None, min_matches: int = 4,
                          occlusion_tol: float = 0.05, matches: tuple[torch.Tensor, torch.Tensor] | None = None
                          ) -> dict:
    """Ground-truth reprojection error (synthetic world) of one generated frame.

    ref_image (3, H, W), ref_depth (H, W) camera-z (+inf = sky) of the reference frame at ref_pose;
    gen_image (3, H, W) generated at commanded pose gen_pose; gen_true_depth (H, W) the TRUE depth
    at gen_pose (for occlusion; optional). Returns {"gt_reproj": median px, "n_points": P}; NaN
    when fewer than min_matches visible matched points.
    """
    ka, kb = matches if matches is not None else match_upscaled(matcher or _default_matcher(), ref_image, gen_image)
    z = _lookup(torch.as_tensor(ref_depth), ka)
    ok = torch.isfinite(z) & (z > 0)
    ka, kb, z = ka[ok], kb[ok], z[ok]
    if ka.shape[0] == 0:
        return {"gt_reproj": math.nan, "n_points": 0}
    pts = backproject(ka, z, ref_pose.double(), camera)
    uv, zc = project_points(pts, gen_pose.double(), camera)
    h, w = ref_depth.shape
    vis = (zc > 1e-6) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    if gen_true_depth is not None:
        zt = _lookup(torch.as_tensor(gen_true_depth), uv)
        vis &= (zc - zt).abs() <= occlusion_tol * zc + 1e-3
    n = int(vis.sum())
    if n < min_matches:
        return {"gt_reproj": math.nan, "n_points": n}
    err = (uv[vis] - kb[vis]).norm(dim=-1)
    return {"gt_reproj": float(err.median()), "n_points": n}


def nanmean(values) -> float:
    a = np.asarray(list(values), dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan
