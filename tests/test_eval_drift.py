"""Geometric drift metrics: ED / SE against kornia, and the synthetic world's ground-truth
reprojection error (true frame ~ 0, wrong pose >> 0)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drnwm.eval import drift


@pytest.fixture(scope="module")
def views():
    from drnwm.utils.images import from_uint8
    from drnwm.synthetic import World, default_camera

    world = World.from_seed(0)
    cam = default_camera(64)
    poses = torch.from_numpy(world.sample_trajectory(12, np.random.default_rng(0)))
    rgb, depth = world.render_many(poses, cam)
    return from_uint8(rgb), torch.from_numpy(depth), poses, cam


def test_ed_se_match_kornia_on_the_same_matches(views):
    from kornia.geometry.epipolar import sampson_epipolar_distance

    from drnwm.geometry.epipolar import fundamental_from_se2
    from drnwm.matching.sift import SiftMatcher

    imgs, _, poses, cam = views
    ka, kb = drift.match_upscaled(SiftMatcher(), imgs[0], imgs[2])
    got = drift.epipolar_errors(imgs[0], imgs[2], poses[0], poses[2], cam, matches=(ka, kb))
    F = fundamental_from_se2(poses[0], poses[2], cam)
    want_se = sampson_epipolar_distance(ka[None], kb[None], F[None], squared=True).mean()
    lines = (F @ torch.cat([ka, torch.ones(len(ka), 1, dtype=ka.dtype)], 1).T).T  # l' = F x
    want_ed = ((lines[:, 0] * kb[:, 0] + lines[:, 1] * kb[:, 1] + lines[:, 2]).abs() / lines[:, :2].norm(dim=1)).mean()
    assert got["n_matches"] == len(ka) >= 8
    assert got["se"] == pytest.approx(float(want_se), rel=1e-6)
    assert got["ed"] == pytest.approx(float(want_ed), rel=1e-6)


def test_gt_reprojection_error_small_for_truth_large_for_wrong_pose(views):
    imgs, depth, poses, cam = views
    true = drift.gt_reprojection_error(imgs[0], depth[0], imgs[1], poses[0], poses[1], cam, depth[1])
    assert true["n_points"] >= 8 and true["gt_reproj"] < 1.0
    wrong_pose = poses[1].clone()
    wrong_pose[2] += 0.15  # the frame shown is not the one commanded: content is ~5 px off
    wrong = drift.gt_reprojection_error(imgs[0], depth[0], imgs[1], poses[0], wrong_pose, cam, None)
    assert wrong["gt_reproj"] > 3.0
    ed_true = drift.epipolar_errors(imgs[0], imgs[1], poses[0], poses[1], cam)["ed"]
    ed_wrong = drift.epipolar_errors(imgs[0], imgs[1], poses[0], wrong_pose, cam)["ed"]
    assert ed_wrong > ed_true


def test_robust_figures_see_a_wrong_motion_and_report_their_coverage(views):
    """The robust protocol's per-case figures (medians, share of matches within 8 px of the
    commanded line, coverage) grade the true frame as following the commanded motion and a frame
    that shows another motion as not; a pair without enough matches has coverage 0 and no figure."""
    imgs, _, poses, cam = views
    true = drift.epipolar_errors(imgs[0], imgs[2], poses[0], poses[2], cam)
    # the frame at pose 2 scored against the motion to pose 8 (same scene, another motion)
    wrong = drift.epipolar_errors(imgs[0], imgs[2], poses[0], poses[8], cam)
    assert true["matched"] == wrong["matched"] == 1.0
    # the median ignores the few mismatches that dominate the mean (true: median 0.02, mean 4.3 px^2)
    assert true["se_median"] < 0.5 < 4.0 < true["se"] and true["epi_inliers"] > 0.9
    assert wrong["se_median"] > 50 and wrong["epi_inliers"] < 0.5
    blank = torch.zeros_like(imgs[2])  # nothing to match
    none = drift.epipolar_errors(imgs[0], blank, poses[0], poses[2], cam)
    assert none["matched"] == 0.0 and none["n_matches"] < 8
    assert all(np.isnan(none[k]) for k in ("se_median", "ed_median", "epi_inliers", "se", "ed"))
