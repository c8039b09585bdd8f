"""Two-view epipolar geometry as pure, batched tensor functions.

Convention (docs/conventions.md): a fundamental matrix F maps a pixel x1 of image 1 to its
epipolar line l2 = F x1 in image 2, so that x2^T F x1 = 0 for corresponding pixels. Pixels are
(u, v) = (column, row) with pixel centres at integers; an image of H x W covers
u in [-0.5, W - 0.5], v in [-0.5, H - 0.5]. Lines are homogeneous (a, b, c) with a u + b v + c = 0.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from drnwm.geometry.camera import Camera, relative_camera_transform


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix [v]x with [v]x w = v x w. v (..., 3) -> (..., 3, 3)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2
    )


def to_homogeneous(x: torch.Tensor) -> torch.Tensor:
    """(..., N, 2) pixels -> (..., N, 3) with w = 1."""
    return torch.cat([x, torch.ones_like(x[..., :1])], -1)


def fundamental_from_poses(K1: torch.Tensor, K2: torch.Tensor, T_1_to_2: torch.Tensor) -> torch.Tensor:
    """F = K2^-T [t]x R K1^-1 for X2 = R X1 + t (camera-1 coordinates to camera-2 coordinates).

    K1, K2 (..., 3, 3), T_1_to_2 (..., 4, 4) -> F (..., 3, 3) with x2^T F x1 = 0. F is scaled to unit
    Frobenius norm (its scale is arbitrary; this keeps residuals comparable). Pure rotation (t = 0)
    gives F = 0: there is no epipolar geometry, and every distance below is then +inf.
    """
    R, t = T_1_to_2[..., :3, :3], T_1_to_2[..., :3, 3]
    E = skew(t) @ R
    F = torch.linalg.inv(K2).transpose(-1, -2) @ E @ torch.linalg.inv(K1)
    norm = torch.linalg.matrix_norm(F, keepdim=True)
    return torch.where(norm > 1e-12, F / norm.clamp_min(1e-300), torch.zeros_like(F))


def fundamental_from_se2(pose_1: torch.Tensor, pose_2: torch.Tensor, camera: Camera,
                         camera_2: Camera | None = None) -> torch.Tensor:
    """F mapping pixels of the image taken at robot pose_1 to epipolar lines in the image at pose_2.

    pose_1, pose_2 (..., 3) SE(2) robot poses (x, y, yaw) -> (..., 3, 3). Both images use `camera`
    (intrinsics and mounting) unless `camera_2` is given.
    """
    camera_2 = camera_2 or camera
    pose_1 = pose_1.to(torch.float64)
    pose_2 = pose_2.to(torch.float64)
    T = relative_camera_transform(pose_1, pose_2, camera)
    K1 = camera.K(dtype=torch.float64, device=pose_1.device)
    K2 = camera_2.K(dtype=torch.float64, device=pose_1.device)
    return fundamental_from_poses(K1, K2, T)


def fundamental_is_degenerate(F: torch.Tensor | None, eps: float = 1e-9) -> bool:
    """True when F is missing or (numerically) zero, e.g. from a pure rotation."""
    return F is None or bool(torch.linalg.matrix_norm(F.to(torch.float64)).max() < eps)


def estimate_fundamental(
    x1: torch.Tensor | np.ndarray,
    x2: torch.Tensor | np.ndarray,
    threshold: float = 3.0,
    min_matches: int = 8,
    method: str = "ransac",
    confidence: float = 0.999,
    max_iters: int = 2000,
    seed: int = 0,
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """Robust F from matches with OpenCV (the paper: RANSAC, 3 px, at least 8 matches).

    x1, x2 (N, 2) pixels in image 1 and image 2 -> (F (3, 3) float64 with x2^T F x1 = 0, or None,
    inliers (N,) bool). None (and no inliers) when there are fewer than `min_matches` matches or the
    estimator finds no model. `method`: "ransac" (cv2.FM_RANSAC) or "magsac" (cv2.USAC_MAGSAC).
    OpenCV's RNG is seeded so that the result is deterministic.
    """
    p1 = np.ascontiguousarray(torch.as_tensor(x1).detach().cpu().numpy(), dtype=np.float64).reshape(-1, 2)
    p2 = np.ascontiguousarray(torch.as_tensor(x2).detach().cpu().numpy(), dtype=np.float64).reshape(-1, 2)
    n = len(p1)
    no_model = (None, torch.zeros(n, dtype=torch.bool))
    if n < max(min_matches, 8) or not (np.isfinite(p1).all() and np.isfinite(p2).all()):
        return no_model
    flags = {"ransac": cv2.FM_RANSAC, "magsac": cv2.USAC_MAGSAC}
    if method not in flags:
        raise ValueError(f"method must be one of {sorted(flags)}, got {method!r}")
    cv2.setRNGSeed(seed)
    try:
        F, mask = cv2.findFundamentalMat(p1, p2, flags[method], threshold, confidence, max_iters)
    except cv2.error:
        return no_model
    if F is None or F.shape != (3, 3) or mask is None or not np.isfinite(F).all():
        return no_model  # OpenCV may also return several stacked 3x3 solutions for 7 points
    F = torch.from_numpy(F.astype(np.float64))
    F = F / torch.linalg.matrix_norm(F).clamp_min(1e-300)
    return F, torch.from_numpy(mask.reshape(-1).astype(bool))


def homography_inlier_ratio(
    x1: torch.Tensor | np.ndarray,
    x2: torch.Tensor | np.ndarray,
    inliers: torch.Tensor | np.ndarray,
    threshold: float = 3.0,
    confidence: float = 0.999,
    max_iters: int = 2000,
    seed: int = 0,
) -> float:
    """Share of the fundamental matrix's inliers that one homography explains equally well.

    x1, x2 (N, 2) the matches given to `estimate_fundamental`, inliers (N,) bool its inlier mask ->
    |H inliers & F inliers| / |F inliers| in [0, 1], with H fitted by OpenCV RANSAC on the same
    matches and threshold (seeded). 0.0 when there are fewer than 4 F inliers or no H is found.
    Near 1 means F is not determined by the data: a pure rotation (no baseline; x2 = K R K^-1 x1
    for every point) or a (near-)planar scene both fit a homography, and RANSAC then returns one
    of a whole family of F that pass through it, with many inliers (docs/masks.md has the
    measured ratios). Hand-written because OpenCV exposes DEGENSAC's test only inside USAC.
    """
    p1 = np.ascontiguousarray(torch.as_tensor(x1).detach().cpu().numpy(), dtype=np.float64).reshape(-1, 2)
    p2 = np.ascontiguousarray(torch.as_tensor(x2).detach().cpu().numpy(), dtype=np.float64).reshape(-1, 2)
    inl = torch.as_tensor(inliers).detach().cpu().numpy().astype(bool).reshape(-1)
    n_f = int(inl.sum())
    if n_f < 4 or len(p1) != len(inl) or not (np.isfinite(p1).all() and np.isfinite(p2).all()):
        return 0.0
    cv2.setRNGSeed(seed)
    try:
        H, mask = cv2.findHomography(p1, p2, cv2.RANSAC, threshold, maxIters=max_iters, confidence=confidence)
    except cv2.error:
        return 0.0
    if H is None or mask is None or not np.isfinite(H).all():
        return 0.0
    return float((mask.reshape(-1).astype(bool) & inl).sum() / n_f)


def epipolar_lines(F: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Lines F x in the second image. F (..., 3, 3), x (..., N, 2) pixels of image 1 -> (..., N, 3)."""
    return to_homogeneous(x.to(F.dtype)) @ F.transpose(-1, -2)


def point_line_distance(x: torch.Tensor, lines: torch.Tensor) -> torch.Tensor:
    """|a u + b v + c| / sqrt(a^2 + b^2). x (..., N, 2), lines (..., N, 3) -> (..., N).

    Hand-written rather than kornia's so that an undefined line (a = b = 0) is +inf instead of a
    large eps-dependent number.
    """
    x = x.to(lines.dtype)
    num = (lines[..., 0] * x[..., 0] + lines[..., 1] * x[..., 1] + lines[..., 2]).abs()
    den = torch.hypot(lines[..., 0], lines[..., 1])
    return torch.where(den > 0, num / den.clamp_min(1e-300), torch.full_like(num, math.inf))


def epipolar_distance(F: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """The paper's ED: pixel distance of x2 to the line F x1 (one-sided, in image 2).

    F (..., 3, 3), x1 (..., N, 2), x2 (..., N, 2) -> (..., N). The same quantity as kornia's
    `left_to_right_epipolar_distance`; kornia's `symmetrical_epipolar_distance` is instead the sum of
    the SQUARED distances in both images (x2 to F x1 and x1 to F^T x2).
    """
    return point_line_distance(x2, epipolar_lines(F, x1))


def sampson_error(F: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """The paper's SE: (x2^T F x1)^2 / ((F x1)_1^2 + (F x1)_2^2 + (F^T x2)_1^2 + (F^T x2)_2^2).

    F (..., 3, 3), x1 (..., N, 2), x2 (..., N, 2) -> (..., N), in squared pixels. This is exactly
    kornia's `sampson_epipolar_distance(x1, x2, F, squared=True)` (used here); `squared=False` would
    be its square root (pixels). It is not kornia's `symmetrical_epipolar_distance`, which sums the
    two squared point-to-line distances instead of using one first-order denominator. A
    correspondence whose lines are both undefined (F = 0) is +inf, never NaN.
    """
    # lazy: kornia takes ~0.2 s to import; only the Sampson error needs it
    from kornia.geometry.epipolar import sampson_epipolar_distance

    dtype = torch.promote_types(F.dtype, torch.float32)
    return sampson_epipolar_distance(x1.to(dtype), x2.to(dtype), F.to(dtype), squared=True)


def line_angle_deg(l1: torch.Tensor, l2: torch.Tensor) -> torch.Tensor:
    """Acute angle between lines in degrees, in [0, 90]. l1, l2 (..., 3) -> (...). Undefined lines: 0."""
    n1, n2 = l1[..., :2], l2[..., :2]
    cross = (n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]).abs()
    dot = (n1 * n2).sum(-1).abs()
    return torch.rad2deg(torch.atan2(cross, dot))


def intersect_lines(
    l1: torch.Tensor,
    l2: torch.Tensor,
    image_size: tuple[int, int],
    min_angle_deg: float = 2.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Intersection z = l1 x l2 of homogeneous lines, dehomogenised, with a validity mask.

    l1, l2 (..., N, 3); image_size (H, W) -> points (..., N, 2) pixels, valid (..., N) bool.
    Invalid (and the point set to NaN-free zeros) when: either line is undefined (a = b = 0), the
    lines meet at an angle below `min_angle_deg` (nearly parallel: the intersection moves by
    noise / sin(angle), e.g. when the three camera centres are nearly collinear), the intersection
    is at infinity, or it lies outside the image u in [-0.5, W - 0.5], v in [-0.5, H - 0.5].
    """
    H, W = image_size
    dtype = torch.promote_types(l1.dtype, torch.float64)
    # Normalise each line so that (a, b) is a unit normal: makes the tests below scale-free.
    n1 = torch.hypot(l1[..., 0], l1[..., 1]).to(dtype)
    n2 = torch.hypot(l2[..., 0], l2[..., 1]).to(dtype)
    defined = (n1 > 1e-12) & (n2 > 1e-12)
    a = l1.to(dtype) / n1.clamp_min(1e-300).unsqueeze(-1)
    b = l2.to(dtype) / n2.clamp_min(1e-300).unsqueeze(-1)
    z = torch.linalg.cross(a, b, dim=-1)
    w = z[..., 2]  # = sin(angle) for unit normals
    finite = w.abs() > 1e-9
    pts = z[..., :2] / torch.where(finite, w, torch.ones_like(w)).unsqueeze(-1)
    angle_ok = line_angle_deg(a, b) >= min_angle_deg
    inside = (pts[..., 0] >= -0.5) & (pts[..., 0] <= W - 0.5) & (pts[..., 1] >= -0.5) & (pts[..., 1] <= H - 0.5)
    valid = defined & finite & angle_ok & inside & torch.isfinite(pts).all(-1)
    pts = torch.where(valid.unsqueeze(-1), pts, torch.zeros_like(pts))
    return pts, valid


def pixel_to_token(x: torch.Tensor, image_size: tuple[int, int], grid: tuple[int, int]) -> torch.Tensor:
    """Token index of pixels on a gh x gw grid (row-major), as docs/conventions.md.

    x (..., N, 2) pixels of an H x W image -> (..., N) int64 in [0, gh * gw); clamped at the borders.
    """
    H, W = image_size
    gh, gw = grid
    row = torch.floor((x[..., 1] + 0.5) * gh / H).long().clamp(0, gh - 1)
    col = torch.floor((x[..., 0] + 0.5) * gw / W).long().clamp(0, gw - 1)
    return row * gw + col


def lines_through_cells(lines: torch.Tensor, image_size: tuple[int, int], grid: tuple[int, int]) -> torch.Tensor:
    """Which token cells each line crosses. lines (N, 3) -> (N, gh * gw) bool.

    A line crosses a cell when the signed values a u + b v + c at the cell's four corners are not all
    of one sign. Undefined lines cross nothing.
    """
    H, W = image_size
    gh, gw = grid
    dtype = torch.promote_types(lines.dtype, torch.float64)
    us = torch.linspace(-0.5, W - 0.5, gw + 1, dtype=dtype)
    vs = torch.linspace(-0.5, H - 0.5, gh + 1, dtype=dtype)
    vv, uu = torch.meshgrid(vs, us, indexing="ij")  # (gh + 1, gw + 1) corner grid
    l = lines.to(dtype)
    vals = l[:, 0, None, None] * uu + l[:, 1, None, None] * vv + l[:, 2, None, None]  # (N, gh+1, gw+1)
    corners = torch.stack([vals[:, :-1, :-1], vals[:, :-1, 1:], vals[:, 1:, :-1], vals[:, 1:, 1:]], -1)
    crosses = (corners.amax(-1) >= 0) & (corners.amin(-1) <= 0)
    defined = torch.hypot(l[:, 0], l[:, 1]) > 1e-12
    return (crosses & defined[:, None, None]).reshape(len(lines), gh * gw)
