"""Rollouts against an oracle: every mode reproduces the ground truth exactly, actions are
composed in SE(2) from the conditioning frame, and batching across cases changes nothing."""

import math

import pytest
import torch

from drnwm.geometry.se2 import relative_pose, se2_compose
from drnwm.rollout.api import RolloutCase, WorldModel
from drnwm.rollout.oracle import OracleWorldModel
from drnwm.rollout.rollout import build_schedule, rollout, rollout_batch

H = W = 8


def analytic_render(poses: torch.Tensor) -> torch.Tensor:
    """A deterministic image per pose (no two test poses give the same image)."""
    u = torch.linspace(-1, 1, W, dtype=torch.float64)
    grid = u[None, :] + 0.5 * u[:, None]
    x, y, yaw = poses[:, 0, None, None], poses[:, 1, None, None], poses[:, 2, None, None]
    img = torch.stack([torch.sin(x + grid), torch.cos(y - grid), torch.sin(yaw + 2 * grid)], 1)
    return img.float()


def curved_case(horizon=16, case_id=0, turn=0.1, speed=0.3):
    step = torch.tensor([speed, 0.0, turn], dtype=torch.float64)
    poses = [torch.tensor([1.0 * case_id, 0.0, 0.2 * case_id], dtype=torch.float64)]
    for _ in range(3 + horizon):
        poses.append(se2_compose(poses[-1], step))
    poses = torch.stack(poses)
    frames = analytic_render(poses)
    return RolloutCase(context=frames[:4], context_poses=poses[:4], future_poses=poses[4:],
                       gt_frames=frames[4:], traj=f"t{case_id}", time=3, case_id=case_id)


@pytest.mark.parametrize("mode,chunk", [("ar", "rolling"), ("anchor", "rolling"), ("anchor", "anchors")])
def test_oracle_rollouts_reproduce_ground_truth(mode, chunk):
    case = curved_case(16)
    wm = OracleWorldModel(analytic_render, (H, W))
    res = rollout(wm, case, mode, 16, chunk_context=chunk)
    assert res.indices == list(range(1, 17))
    assert torch.equal(res.frames, case.gt_frames)


class RecordingWorldModel(WorldModel):
    """Checks the relative quantities of every request against the world poses."""

    supports_future = True

    def __init__(self):
        self.image_size = (H, W)
        self.notes = []
        self.requests = []
        self.calls = 0

    def generate(self, requests, generator=None):
        self.calls += 1
        self.requests.extend(requests)
        return [analytic_render(r.target_poses) for r in requests]


def test_actions_are_composed_from_the_conditioning_frame():
    case = curved_case(16, turn=0.3)
    wm = RecordingWorldModel()
    rollout(wm, case, "ar", 16)
    start = case.context_poses[-1]
    bug_differs = 0
    for r in wm.requests:
        expected = relative_pose(r.context_poses[-1], r.target_poses)
        assert torch.allclose(r.rel_poses, expected)
        # One step of the commanded motion, in the latest frame: (0.3, 0, 0.3) for every step.
        assert torch.allclose(r.rel_poses, torch.tensor([[0.3, 0.0, 0.3]], dtype=torch.float64), atol=1e-9)
        assert r.rel_t.tolist() == [1]
        # NWM's bug: the action relative to the start frame differs as soon as the robot turned.
        nwm_bug = r.target_poses - start
        bug_differs += not torch.allclose(nwm_bug, r.rel_poses, atol=1e-3)
    assert bug_differs >= 14


def test_anchor_requests_carry_inverse_actions():
    case = curved_case(16, turn=0.2)
    wm = RecordingWorldModel()
    rollout(wm, case, "anchor", 16, chunk_context="rolling")
    chunks = [r for r in wm.requests if r.future is not None]
    assert len(chunks) == 4 and wm.calls == 5
    for r in chunks:
        assert torch.allclose(r.rel_poses_inv, relative_pose(r.future_pose.expand(3, 3), r.target_poses))
        assert (r.rel_poses_inv[:, 0] < 0).all()  # targets lie behind the future anchor
        assert r.rel_t_future.tolist() == [-3, -2, -1]
        assert r.rel_t.tolist() == [1, 2, 3]
    anchors = [r for r in wm.requests if r.future is None]
    assert [r.rel_t.item() for r in anchors] == [4, 8, 12, 16]


def test_rollout_batch_merges_cases_into_one_call_per_step():
    cases = [curved_case(16, i) for i in range(3)]
    wm = RecordingWorldModel()
    sched = build_schedule("anchor", 16, chunk_context="anchors")
    results = rollout_batch(wm, cases, sched)
    assert wm.calls == 2
    for res, case in zip(results, cases):
        assert torch.equal(res.frames, case.gt_frames)


def test_max_batch_splits_calls():
    cases = [curved_case(8, i) for i in range(3)]
    wm = RecordingWorldModel()
    wm.max_batch = 2
    rollout_batch(wm, cases, build_schedule("ar", 8))
    assert wm.calls == 8 * 2
