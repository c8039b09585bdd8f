"""Bidirectional epipolar masks: exact geometry, SIFT + RANSAC, gating, degenerate inputs, smoothing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drnwm.errors import ConfigError
from drnwm.geometry.camera import backproject, project_points
from drnwm.geometry.epipolar import fundamental_from_se2, pixel_to_token
from drnwm.masks import MaskConfig, build_triplet_masks, masks_from_correspondences, reliability, smooth_chunk_masks
from drnwm.matching import SiftMatcher

SIZE, GRID = (224, 224), (14, 14)
P = torch.tensor([[0.0, 0.0, 0.0], [0.45, 0.08, 0.18], [0.9, 0.3, 0.36]], dtype=torch.float64)


@pytest.fixture(scope="module")
def world():
    scene = pytest.importorskip("drnwm.synthetic.scene")
    return scene.World.from_seed(0), scene.default_camera(224)


@pytest.fixture(scope="module")
def frames(world):
    w, cam = world
    out = [w.render(p.numpy(), cam, supersample=1) for p in P]
    return [o[0] for o in out], [o[1] for o in out]


def exact_correspondences(world, depth_p, step=6):
    """Pixels of p with depth -> the same 3-D points projected into g and f (all visible)."""
    _, cam = world
    v, u = np.mgrid[3:224:step, 3:224:step]
    d = depth_p[v, u]
    keep = np.isfinite(d)
    xp = torch.tensor(np.stack([u[keep], v[keep]], -1), dtype=torch.float64)
    X = backproject(xp, torch.tensor(d[keep], dtype=torch.float64), P[0], cam)
    (xg, zg), (xf, zf) = project_points(X, P[1], cam), project_points(X, P[2], cam)
    ok = (zg > 0) & (zf > 0) & (xf >= 0).all(1) & (xf <= 223).all(1)
    return xp[ok], xg[ok], xf[ok], zg[ok]


def test_exact_geometry_enables_true_goal_token(world, frames):
    _, cam = world
    xp, xg, xf, _ = exact_correspondences(world, frames[1][0])
    F_pg, F_fg = fundamental_from_se2(P[0], P[1], cam), fundamental_from_se2(P[2], P[1], cam)
    res = masks_from_correspondences(xp, xf, F_pg, F_fg, SIZE, GRID, "point", min_angle_deg=5.0)
    assert res.n_valid > 50
    err = (res.goal_points[res.valid] - xg[res.valid]).norm(dim=-1)
    assert err.median() < 0.5
    tok_p, tok_f = pixel_to_token(xp, SIZE, GRID)[res.valid], pixel_to_token(xf, SIZE, GRID)[res.valid]
    tok_g = pixel_to_token(xg, SIZE, GRID)[res.valid]
    hit_p = res.M_past[tok_p, tok_g].float().mean()
    hit_f = res.M_fut[tok_f, tok_g].float().mean()
    assert hit_p >= 0.95 and hit_f >= 0.95
    # Rows of source tokens with no valid correspondence stay all True; restricted rows are sparse.
    used = torch.zeros(196, dtype=torch.bool)
    used[tok_p] = True
    assert res.M_past[~used].all()
    assert (res.M_past[used].sum(1) < 196).all() and res.M_past.any(1).all()


def test_line_variant_contains_true_token(world, frames):
    _, cam = world
    xp, xg, xf, _ = exact_correspondences(world, frames[1][0], step=12)
    F_pg = fundamental_from_se2(P[0], P[1], cam)
    res = masks_from_correspondences(xp, xf, F_pg, None, SIZE, GRID, "line")
    tok_p, tok_g = pixel_to_token(xp, SIZE, GRID), pixel_to_token(xg, SIZE, GRID)
    inside = (xg >= -0.5).all(1) & (xg <= 223.5).all(1)
    assert res.M_past[tok_p[inside], tok_g[inside]].float().mean() >= 0.95
    assert res.M_fut.all()  # no future anchor: M_fut stays open
    assert res.M_past.any(1).all()


def test_reliability_formula():
    assert reliability(16, True) == 0.0
    assert reliability(40, True) == pytest.approx(0.5)
    assert reliability(64, True) == 1.0 and reliability(500, True) == 1.0
    assert reliability(100, False) == 0.0


def test_sift_ransac_intersection_error(world, frames):
    """The paper's training path on rendered frames; error vs. the true projection (reported)."""
    imgs, depths = frames
    _, cam = world
    t = build_triplet_masks(*imgs, source="matches", matcher=SiftMatcher(), cfg=MaskConfig())
    assert not t.gated and t.reliability >= 0.1
    res = t.result
    assert res.n_valid >= 10
    xp = t.pts_past[res.valid].double()
    d = torch.tensor(depths[0][xp[:, 1].round().long(), xp[:, 0].round().long()], dtype=torch.float64)
    finite = torch.isfinite(d)
    X = backproject(xp[finite], d[finite], P[0], cam)
    xg_true, _ = project_points(X, P[1], cam)
    err = (res.goal_points[res.valid][finite] - xg_true).norm(dim=-1)
    print(f"SIFT+RANSAC intersection error: median {err.median():.2f} px, n={len(err)}")
    # measured: median 0.72 px (n = 24); bound 2 px (~3x margin; one token is 16 px)
    assert err.median() < 2.0


def test_poses_source_matches_exact_f(world, frames):
    imgs, _ = frames
    _, cam = world
    t = build_triplet_masks(imgs[0], None, imgs[2], source="poses", matcher=SiftMatcher(), camera=cam,
                            pose_p=P[0], pose_g=P[1], pose_f=P[2])
    assert not t.gated and t.result.n_valid >= 10
    assert set(t.pair_reliability) == {"p->f"}


def _check_masks(t):
    for M in (t.M_past, t.M_fut):
        assert M.dtype == torch.bool and M.shape == (196, 196)
        assert M.any(1).all(), "an all-False attention row"
    assert math.isfinite(t.reliability)
    if t.result is not None:
        assert torch.isfinite(t.result.goal_points).all()


@pytest.mark.parametrize("case", ["black", "identical", "rotation", "no_matches"])
@pytest.mark.parametrize("source", ["matches", "poses"])
def test_degenerate_inputs(world, frames, case, source):
    w, cam = world
    imgs, _ = frames
    poses = [P[0], P[1], P[2]]
    if case == "black":
        imgs = [imgs[0], np.zeros_like(imgs[1]), np.zeros_like(imgs[2])]
    elif case == "identical":
        imgs, poses = [imgs[0]] * 3, [P[0]] * 3
    elif case == "rotation":
        poses = [P[0], P[0] + torch.tensor([0, 0, 0.1]), P[0] + torch.tensor([0, 0, 0.2])]
        imgs = [w.render(p.numpy(), cam, supersample=1)[0] for p in poses]
    else:
        imgs = [np.full_like(imgs[0], 90)] * 3
    t = build_triplet_masks(*imgs, source=source, matcher=SiftMatcher(), camera=cam,
                            pose_p=poses[0], pose_g=poses[1], pose_f=poses[2])
    _check_masks(t)
    if case in ("black", "no_matches"):
        assert t.gated and t.M_past.all() and t.M_fut.all()
    if case == "rotation":
        # poses: F = 0 (no baseline); matches: RANSAC fits some F, but a homography explains its inliers
        assert t.gated
    if case == "identical":
        # No baseline, so no epipolar geometry: poses give F = 0; matches give zero-disparity pairs that
        # the identity homography explains (ratio 1.0 on every pair, measured). Either way: gated, open.
        assert t.gated and t.reliability == 0.0 and t.M_past.all() and t.M_fut.all()
        if source == "matches":
            assert min(t.homography_ratio.values()) >= MaskConfig().max_homography_ratio


def test_masks_from_correspondences_empty_and_zero_f():
    res = masks_from_correspondences(torch.zeros(0, 2), torch.zeros(0, 2), torch.eye(3), torch.eye(3))
    assert res.M_past.all() and res.M_fut.all() and res.valid.numel() == 0
    x = torch.rand(10, 2) * 224
    res = masks_from_correspondences(x, x, torch.zeros(3, 3), torch.zeros(3, 3))
    assert res.M_past.all() and not res.valid.any()


def test_smooth_chunk_masks():
    L = 4
    m = torch.zeros(3, L, L, dtype=torch.bool)
    m[:, 0, 0] = True  # a stable cell stays on
    m[0, 1, 1] = True  # a cell that moves every frame
    m[1, 1, 2] = True
    m[2, 1, 3] = True
    m[:, 2:] = True  # unrestricted rows
    m[1, 0, 1] = True  # a one-frame flicker is suppressed (0.4 < 0.5)
    out = smooth_chunk_masks(m, alpha=0.6, tau_temp=0.5)
    assert out.shape == m.shape and out.dtype == torch.bool
    assert out[:, 0, 0].all() and not out[1, 0, 1]
    assert out[1, 1].tolist() == [False, True, False, False]  # 0.6 on the old cell wins
    assert out[2, 1].tolist() == [False, False, False, True]  # all below 0.5: falls back to frame 2
    assert out.any(-1).all() and out[:, 2:].all()
    assert torch.equal(out[0], m[0])
    batched = smooth_chunk_masks(torch.stack([m, m]))
    assert torch.equal(batched[0], out)


def test_mask_config_validation_and_key():
    from drnwm.errors import ConfigError

    with pytest.raises(ConfigError):
        MaskConfig(variant="cone")
    a, b = MaskConfig(), MaskConfig(alpha=0.5)
    assert a.key(source="matches") != b.key(source="matches") != a.key(source="poses")
    assert MaskConfig.from_dict(a.to_dict()) == a


@pytest.mark.parametrize("turn", [0.15, -0.3])
def test_matches_gates_turning_in_place_but_not_real_motion(world, frames, turn):
    """RANSAC fits an arbitrary F with many inliers to a pure rotation; the homography test gates it."""
    w, cam = world
    start = torch.tensor([1.0, -0.5, 0.4], dtype=torch.float64)
    poses = [start, start + torch.tensor([0, 0, turn]), start + torch.tensor([0, 0, 2 * turn])]
    imgs = [w.render(p.numpy(), cam, supersample=1)[0] for p in poses]
    cfg = MaskConfig()
    t = build_triplet_masks(*imgs, source="matches", matcher=SiftMatcher(), cfg=cfg)
    assert t.gated and t.M_past.all() and t.M_fut.all()
    assert max(t.homography_ratio.values()) >= cfg.max_homography_ratio
    # Without the test the same triplet passes as reliable: the failure this guards against.
    off = build_triplet_masks(*imgs, source="matches", matcher=SiftMatcher(), cfg=MaskConfig(max_homography_ratio=None))
    assert not off.gated and off.reliability > 0.5
    # Forward + turn (the module's triplet P): real epipolar geometry, not gated.
    normal = build_triplet_masks(*frames[0], source="matches", matcher=SiftMatcher(), cfg=cfg)
    print("homography ratios: rotation", t.homography_ratio, "forward+turn", normal.homography_ratio)
    assert not normal.gated and max(normal.homography_ratio.values()) < cfg.max_homography_ratio


@pytest.mark.parametrize("bad, field", [({"tau_rel": 1.5}, "tau_rel"), ({"tau_temp": 1.0}, "tau_temp"),
                                        ({"n_min": -1}, "n_min"), ({"alpha": 1.0}, "alpha")])
def test_mask_config_refuses_values_outside_the_papers_ranges(bad, field):
    from drnwm.errors import ConfigFieldError

    with pytest.raises(ConfigFieldError, match=rf"MaskConfig\.{field}") as err:
        MaskConfig(**bad)
    # the field is data, so the training config re-labels the error without parsing its message
    assert err.value.field.startswith(field)
    assert str(err.value.relabeled("masks")) == str(err.value).replace("MaskConfig.", "masks.", 1)
