"""A shared rollout case for the model-path tests: 4 random context frames and an arc of 8 future
poses (0.1 forward, 0.05 rad per frame), the same in every test that pins or compares rollouts."""

from __future__ import annotations

import torch

from drnwm.geometry.se2 import se2_compose
from drnwm.rollout.api import RolloutCase


def arc_case(size: int = 16, future: int = 8) -> RolloutCase:
    step = torch.tensor([0.1, 0.0, 0.05], dtype=torch.float64)
    poses = [torch.zeros(3, dtype=torch.float64)]
    for _ in range(3 + future):
        poses.append(se2_compose(poses[-1], step))
    poses = torch.stack(poses)
    ctx = torch.rand(4, 3, size, size, generator=torch.Generator().manual_seed(0)) * 2 - 1
    return RolloutCase(ctx, poses[:4], poses[4:], traj="t0", time=3, case_id=0)
