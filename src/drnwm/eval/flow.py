"""Dense geometric metric (synthetic world): optical-flow end-point error against the exact flow.

For a generated frame that should show the scene from the commanded pose `gen_pose`, given the last
REAL context frame (taken at `ref_pose`, whose true depth the synthetic world gives):

1. Exact flow. Every pixel centre (u, v) of the reference frame with finite, positive depth z is
   lifted to 3-D (`geometry.camera.backproject` at ref_pose) and projected into the commanded view
   (`project_points` at gen_pose): flow = uv' - uv. A pixel is VALID when its depth is finite and
   positive, its projection lies in front of the camera (z' > 0) and inside the image
   (u', v' in [-0.5, W - 0.5]), and, when the true depth at gen_pose is given, it is not occluded
   there (|z' - depth_gen(uv')| <= 5 % of z'): an occluded point's motion cannot be seen in any
   image of the commanded view, so no flow estimator could be scored on it.
2. Estimated flow. OpenCV's Farneback flow (`cv2.calcOpticalFlowFarneback`) from the reference
   frame to the generated frame, both converted to grey uint8; frames smaller than `min_side`
   pixels are upscaled (bicubic) first and the flow is scaled back to the original pixel grid
   (Farneback's polynomial expansion needs a few pixels of support per level, and the synthetic
   world moves by 25 px in 4 frames at 64 px; the settings were chosen on the synthetic world with
   the true future frame, see docs/eval.md).
3. EPE = mean over valid pixels of |estimated - exact| (pixels of the ORIGINAL frame); NaN when
   fewer than `min_valid` pixels are valid.

A frame that follows the commanded motion has a flow close to the exact one; a copy of the
reference frame has flow ~0, so its EPE is about the mean exact-flow magnitude (also returned, as
`exact_mag`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from drnwm.geometry.camera import Camera
from drnwm.geometry.reprojection import exact_flow  # noqa: F401 - re-exported: the metric's step 1
from drnwm.utils.images import to_uint8

# Farneback settings (OpenCV's argument order): pyramid scale, levels, window, iterations, poly_n,
# poly_sigma. Chosen on the synthetic world with the true future frame (docs/eval.md).
FARNEBACK = dict(pyr_scale=0.5, levels=5, winsize=21, iterations=5, poly_n=7, poly_sigma=1.5, flags=0)
MIN_SIDE = 128


def _grey_u8(img: torch.Tensor | np.ndarray) -> np.ndarray:
    """(3, H, W) float in [-1, 1] (or (H, W, 3) uint8) -> (H, W) uint8 grey."""
    if isinstance(img, torch.Tensor):
        img = to_uint8(img)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def farneback_flow(ref_image, gen_image, min_side: int = MIN_SIDE, params: dict | None = None) -> np.ndarray:
    """Farneback flow ref -> gen, (H, W, 2) float64 (du, dv) in pixels of the original frames.

    ref_image, gen_image: (3, H, W) float in [-1, 1] or (H, W, 3) uint8. Frames smaller than
    `min_side` are upscaled bicubically first; the flow is resampled back (area) and rescaled.
    """
    a, b = _grey_u8(ref_image), _grey_u8(gen_image)
    h, w = a.shape
    s = max(1.0, min_side / min(h, w))
    if s > 1.0:
        size = (int(round(w * s)), int(round(h * s)))
        a = cv2.resize(a, size, interpolation=cv2.INTER_CUBIC)
        b = cv2.resize(b, size, interpolation=cv2.INTER_CUBIC)
    p = dict(FARNEBACK, **(params or {}))
    flow = cv2.calcOpticalFlowFarneback(a, b, None, p["pyr_scale"], p["levels"], p["winsize"], p["iterations"],
                                        p["poly_n"], p["poly_sigma"], p["flags"])
    if s > 1.0:
        sx, sy = a.shape[1] / w, a.shape[0] / h
        flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_AREA)
        flow = flow / np.array([sx, sy], dtype=np.float32)
    return flow.astype(np.float64)


def flow_error(ref_image, gen_image, ref_depth, ref_pose, gen_pose, camera: Camera, gen_depth=None,
               min_valid: int = 16, params: dict | None = None) -> dict:
    """EPE of the Farneback flow ref -> gen against the exact flow (module doc).

    Returns {"flow_epe": mean px over valid pixels, "exact_mag": mean |exact flow| over the same
    pixels (= the EPE of a zero flow), "n_valid": valid pixels}; NaNs when n_valid < min_valid.
    """
    exact, valid = exact_flow(ref_depth, ref_pose, gen_pose, camera, gen_depth)
    n = int(valid.sum())
    if n < min_valid:
        return {"flow_epe": math.nan, "exact_mag": math.nan, "n_valid": n}
    est = farneback_flow(ref_image, gen_image, params=params)
    err = np.linalg.norm(est[valid] - exact[valid], axis=-1)
    return {"flow_epe": float(err.mean()), "exact_mag": float(np.linalg.norm(exact[valid], axis=-1).mean()),
            "n_valid": n}
