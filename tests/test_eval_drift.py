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
