"""ED / SE of generated frames: a frame that follows the commanded motion scores far lower."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drnwm.eval.geometric import frame_geometry, geometric_metrics, pair_geometry

CTX = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)
TARGET = torch.tensor([0.5, 0.1, 0.2], dtype=torch.float64)
WRONG = torch.tensor([0.5, -0.25, -0.15], dtype=torch.float64)  # rendered from a pose the command did not ask for


@pytest.fixture(scope="module")
def views():
    scene = pytest.importorskip("drnwm.synthetic.scene")
    world, cam = scene.World.from_seed(0), scene.default_camera(224)
    r = lambda p: world.render(p.numpy(), cam, supersample=1)[0]  # noqa: E731
    return cam, r(CTX), r(TARGET), r(WRONG)


@pytest.mark.parametrize("f_source", ["pose", "gt"])
def test_true_frame_scores_far_lower_than_wrong_pose(views, f_source):
    cam, ctx, true, wrong = views
    m = geometric_metrics([ctx, ctx], [true, wrong], camera=cam, context_poses=[CTX, CTX],
                          target_poses=[TARGET, TARGET], f_source=f_source, gt_frames=[true, true])
    good, bad = m["pairs"]
    print(f"[{f_source}] true: ED {good['ed']:.2f} px SE {good['se']:.2f} px^2 med {good['ed_median']:.2f}/{good['se_median']:.2f} "
          f"in8px {good['inlier_fraction']:.2f} (n={good['n_matches']}); "
          f"wrong: ED {bad['ed']:.2f} px SE {bad['se']:.2f} px^2 med {bad['ed_median']:.2f}/{bad['se_median']:.2f} "
          f"in8px {bad['inlier_fraction']:.2f} (n={bad['n_matches']})")
    assert good["ok"] and bad["ok"] and m["n_insufficient"] == 0
    assert bad["ed_median"] > 5 * good["ed_median"]
    assert bad["se_median"] > 10 * good["se_median"]
    assert bad["ed"] > 2 * good["ed"] and bad["inlier_fraction"] < good["inlier_fraction"]


def test_insufficient_pairs_are_counted_not_dropped(views):
    cam, ctx, true, _ = views
    black = np.zeros_like(ctx)
    m = geometric_metrics([ctx, ctx], [true, black], camera=cam, context_poses=[CTX, CTX],
                          target_poses=[TARGET, TARGET])
    assert m["n_pairs"] == 2 and m["n_ok"] == 1 and m["n_insufficient"] == 1
    assert not m["pairs"][1]["ok"] and math.isnan(m["pairs"][1]["ed"]) and "matches" in m["pairs"][1]["reason"]
    assert math.isfinite(m["ed"]) and m["ed"] == m["pairs"][0]["ed"]


def test_pure_rotation_command_is_reported(views):
    cam, ctx, true, _ = views
    p = frame_geometry(ctx, ctx, camera=cam, context_pose=CTX, target_pose=CTX + torch.tensor([0, 0, 0.1]))
    assert not p.ok and "rotation" in p.reason
    assert not pair_geometry(None, torch.zeros(3, 2), torch.zeros(3, 2)).ok
