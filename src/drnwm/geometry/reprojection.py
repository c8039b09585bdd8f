"""Exact image motion from depth: where the pixels of one view of a known scene land in another.

Pure batched geometry on a camera-z depth map and two SE(2) world poses (`geometry.camera`
conventions). The flow metric (`drnwm.eval.flow`, step 1 of its docstring) and the epipolar masks'
exact-correspondence upper bound (`drnwm.synthetic.geometry.ExactCorrespondences`) both use it.
"""

from __future__ import annotations

import numpy as np
import torch

from drnwm.geometry.camera import Camera, backproject, project_points


def exact_flow(ref_depth: torch.Tensor | np.ndarray, ref_pose: torch.Tensor, gen_pose: torch.Tensor, camera: Camera,
               gen_depth: torch.Tensor | np.ndarray | None = None, occlusion_tol: float = 0.05
               ) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow of every reference pixel under the motion ref_pose -> gen_pose.

    ref_depth (H, W) camera-z at ref_pose (+inf = sky); poses (3,) world SE(2); gen_depth (H, W) the
    true depth at gen_pose (occlusion test; optional). Returns flow (H, W, 2) float64 (du, dv) in
    pixels and valid (H, W) bool (module doc).
    """
    d = torch.as_tensor(np.asarray(ref_depth), dtype=torch.float64)
    h, w = d.shape
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    uv = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
    z = d.reshape(-1)
    ok = torch.isfinite(z) & (z > 0)
    zs = torch.where(ok, z, torch.ones_like(z))
    pts = backproject(uv, zs, torch.as_tensor(ref_pose, dtype=torch.float64), camera)
    uv2, z2 = project_points(pts, torch.as_tensor(gen_pose, dtype=torch.float64), camera)
    ok &= (z2 > 1e-6) & (uv2[:, 0] >= -0.5) & (uv2[:, 0] <= w - 0.5) & (uv2[:, 1] >= -0.5) & (uv2[:, 1] <= h - 0.5)
    if gen_depth is not None:
        g = torch.as_tensor(np.asarray(gen_depth), dtype=torch.float64)
        col = torch.round(uv2[:, 0]).long().clamp(0, w - 1)
        row = torch.round(uv2[:, 1]).long().clamp(0, h - 1)
        zt = g[row, col]
        ok &= torch.isfinite(zt) & ((z2 - zt).abs() <= occlusion_tol * z2 + 1e-3)
    flow = (uv2 - uv).reshape(h, w, 2)
    flow[~ok.reshape(h, w)] = 0.0
    return flow.numpy(), ok.reshape(h, w).numpy()
