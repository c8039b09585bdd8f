"""Epipolar geometry: F from poses, ED/SE, robust F, line intersection (exact and noisy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drnwm.geometry.camera import Camera, backproject, project_points
from drnwm.geometry.epipolar import (
    epipolar_distance,
    epipolar_lines,
    estimate_fundamental,
    fundamental_from_se2,
    intersect_lines,
    lines_through_cells,
    pixel_to_token,
    point_line_distance,
    sampson_error,
    skew,
)

CAM = Camera.from_fov(224, 224, 90.0, mount_height=0.5, pitch=math.radians(5.0))


def visible_points(poses, n=400, seed=0):
    """Random 3-D points in front of every camera in `poses` (P, 3) and their pixels in each view."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(n, 2, generator=g, dtype=torch.float64) * 200 + 12
    depth = torch.rand(n, generator=g, dtype=torch.float64) * 8 + 2
    X = backproject(uv, depth, poses[0], CAM)
    proj = [project_points(X, p, CAM) for p in poses]
    ok = torch.stack([(z > 0.1) & (x[:, 0] > 0) & (x[:, 0] < 223) & (x[:, 1] > 0) & (x[:, 1] < 223)
                      for x, z in proj]).all(0)
    return X[ok], [x[ok] for x, _ in proj]


TURN = torch.tensor([[0.0, 0.0, 0.0], [0.6, 0.15, 0.25], [1.2, 0.6, 0.5]], dtype=torch.float64)
STRAIGHT = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)


def test_skew_is_cross_product():
    a, b = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    assert torch.allclose((skew(a) @ b.unsqueeze(-1)).squeeze(-1), torch.linalg.cross(a, b))


def test_epipolar_constraint_from_poses_random_points():
    _, (x1, x2, _) = visible_points(TURN)
    F = fundamental_from_se2(TURN[0], TURN[1], CAM)
    # The line F x1 in image 2 passes through x2: sub-micro-pixel distance.
    assert epipolar_distance(F, x1, x2).max() < 1e-6
    # And not for shuffled correspondences.
    assert epipolar_distance(F, x1, x2.flip(0)).median() > 1.0


def test_epipolar_constraint_from_world_depth():
    scene = pytest.importorskip("drnwm.synthetic.scene")
    world, cam = scene.World.from_seed(0), scene.default_camera(224)
    p1, p2 = TURN[0], TURN[1]
    _, depth = world.render(p1.numpy(), cam, supersample=1)
    v, u = np.mgrid[0:224:7, 0:224:7]
    d = depth[v, u]
    keep = np.isfinite(d)
    uv = torch.tensor(np.stack([u[keep], v[keep]], -1), dtype=torch.float64)
    X = backproject(uv, torch.tensor(d[keep], dtype=torch.float64), p1, cam)
    x2, z2 = project_points(X, p2, cam)
    F = fundamental_from_se2(p1, p2, cam)
    x1h = torch.cat([uv, torch.ones(len(uv), 1, dtype=torch.float64)], 1)
    x2h = torch.cat([x2, torch.ones(len(uv), 1, dtype=torch.float64)], 1)
    algebraic = (x2h * (x1h @ F.T)).sum(-1)
    assert len(uv) > 300
    assert algebraic.abs().max() < 1e-9
    assert epipolar_distance(F, uv[z2 > 0], x2[z2 > 0]).max() < 1e-4


def test_distances_match_paper_formulas_and_kornia():
    _, (x1, x2, _) = visible_points(TURN)
    F = fundamental_from_se2(TURN[0], TURN[2], CAM)
    x2n = x2 + torch.randn_like(x2) * 2
    h1 = torch.cat([x1, torch.ones(len(x1), 1, dtype=torch.float64)], 1)
    h2 = torch.cat([x2n, torch.ones(len(x1), 1, dtype=torch.float64)], 1)
    Fx, Ftx = h1 @ F.T, h2 @ F
    r = (h2 * Fx).sum(-1)
    se_paper = r**2 / (Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)
    ed_paper = r.abs() / torch.hypot(Fx[:, 0], Fx[:, 1])
    assert torch.allclose(sampson_error(F, x1, x2n).double(), se_paper, rtol=1e-6)
    assert torch.allclose(epipolar_distance(F, x1, x2n), ed_paper, rtol=1e-9)
    from kornia.geometry.epipolar import left_to_right_epipolar_distance

    assert torch.allclose(left_to_right_epipolar_distance(x1, x2n, F), ed_paper, rtol=1e-6)
    # SE is scale-free in F.
    assert torch.allclose(sampson_error(7 * F, x1, x2n).double(), se_paper, rtol=1e-6)


def test_degenerate_f_gives_inf_not_nan():
    # Pure rotation: t = 0, F = 0.
    F = fundamental_from_se2(torch.tensor([0.0, 0, 0.0]), torch.tensor([0.0, 0, 0.4]), CAM)
    assert torch.count_nonzero(F) == 0
    x = torch.rand(5, 2) * 100
    assert torch.isinf(epipolar_distance(F, x, x)).all()
    assert not torch.isnan(sampson_error(F, x, x)).any()
    assert torch.isinf(point_line_distance(x, torch.zeros(5, 3))).all()


def test_estimate_fundamental_recovers_geometry_and_is_deterministic():
    _, (x1, x2, _) = visible_points(TURN, n=300)
    g = torch.Generator().manual_seed(1)
    x2n = x2 + torch.randn(x2.shape, generator=g, dtype=torch.float64) * 0.5
    outliers = torch.rand(40, 2, generator=g, dtype=torch.float64) * 224
    a = torch.cat([x1, outliers])
    b = torch.cat([x2n, outliers.flip(0)])
    F, inl = estimate_fundamental(a, b)
    F2, inl2 = estimate_fundamental(a, b)
    assert F is not None and torch.equal(inl, inl2) and torch.allclose(F, F2)
    assert inl[: len(x1)].float().mean() > 0.9
    assert inl[len(x1):].float().mean() < 0.3
    assert epipolar_distance(F, x1, x2).median() < 1.0
    Fm, _ = estimate_fundamental(a, b, method="magsac")
    assert Fm is not None and epipolar_distance(Fm, x1, x2).median() < 1.0
    # Too few matches: no model, no inliers.
    F0, inl0 = estimate_fundamental(a[:7], b[:7])
    assert F0 is None and not inl0.any()


def test_intersection_lands_on_true_projection_exact():
    _, (xp, xg, xf) = visible_points(TURN)
    F_pg = fundamental_from_se2(TURN[0], TURN[1], CAM)
    F_fg = fundamental_from_se2(TURN[2], TURN[1], CAM)
    z, valid = intersect_lines(epipolar_lines(F_pg, xp), epipolar_lines(F_fg, xf), (224, 224), min_angle_deg=2.0)
    assert valid.float().mean() > 0.3
    err = (z[valid] - xg[valid]).norm(dim=-1)
    assert err.median() < 0.5 and err.max() < 1e-3


def test_collinear_centres_rejected_not_wild():
    _, (xp, xg, xf) = visible_points(STRAIGHT)
    F_pg = fundamental_from_se2(STRAIGHT[0], STRAIGHT[1], CAM)
    F_fg = fundamental_from_se2(STRAIGHT[2], STRAIGHT[1], CAM)
    # Noisy matches: without rejection the near-parallel lines would send z far off.
    g = torch.Generator().manual_seed(2)
    xp_n = xp + torch.randn(xp.shape, generator=g, dtype=torch.float64) * 0.5
    z, valid = intersect_lines(epipolar_lines(F_pg, xp_n), epipolar_lines(F_fg, xf), (224, 224), min_angle_deg=5.0)
    assert valid.float().mean() < 0.05
    if valid.any():
        assert (z[valid] - xg[valid]).norm(dim=-1).max() < 16
    assert torch.isfinite(z).all()


def test_intersect_lines_validity_cases():
    l1 = torch.tensor([[1.0, 0, -50], [1.0, 0, -50], [1.0, 0, -50], [0.0, 0, 1], [1.0, 0, -500]])
    l2 = torch.tensor([[0.0, 1, -60], [1.0, 0.001, -80], [2.0, 0, -100], [0.0, 1, -5], [0.0, 1, -5]])
    z, valid = intersect_lines(l1, l2, (224, 224), min_angle_deg=2.0)
    assert valid.tolist() == [True, False, False, False, False]  # ok, near-parallel, parallel, undefined, outside
    assert torch.allclose(z[0], torch.tensor([50.0, 60.0], dtype=z.dtype))
    assert torch.isfinite(z).all()


def test_token_index_and_line_cells():
    x = torch.tensor([[-0.5, -0.5], [15.4, 0.0], [15.6, 0.0], [223.4, 223.4], [0, 16.0]])
    assert pixel_to_token(x, (224, 224), (14, 14)).tolist() == [0, 0, 1, 195, 14]
    cells = lines_through_cells(torch.tensor([[0.0, 1.0, -100.0]]), (224, 224), (14, 14))  # v = 100: row 6
    assert cells.reshape(14, 14)[6].all() and cells.sum() == 14
