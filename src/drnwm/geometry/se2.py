"""SE(2) robot poses as (..., 3) tensors (x, y, yaw): yaw in radians, counter-clockwise from +x.

Relative motion is always computed by composing transforms (T_ref^-1 @ T_target), never by
summing per-step deltas expressed in different frames. All functions broadcast over leading dims
and keep the input dtype (use float64 for poses read from datasets).
"""

from __future__ import annotations

import math

import torch


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Wrap angles to [-pi, pi). Shape preserved."""
    return torch.remainder(theta + math.pi, 2 * math.pi) - math.pi


def se2_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """(..., 3) poses -> (..., 3, 3) homogeneous matrices T_world_robot."""
    x, y, yaw = pose.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    rows = [torch.stack([c, -s, x], -1), torch.stack([s, c, y], -1), torch.stack([zero, zero, one], -1)]
    return torch.stack(rows, -2)


def matrix_to_se2(mat: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) homogeneous matrices -> (..., 3) poses with yaw in [-pi, pi)."""
    yaw = torch.atan2(mat[..., 1, 0], mat[..., 0, 0])
    return torch.stack([mat[..., 0, 2], mat[..., 1, 2], wrap_angle(yaw)], -1)


def se2_inverse(pose: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3): the inverse transform (pose of the world origin in the robot frame)."""
    x, y, yaw = pose.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([-(c * x + s * y), s * x - c * y, wrap_angle(-yaw)], -1)


def se2_compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a (..., 3), b (..., 3) -> a ∘ b (..., 3): T_world_b' = T_world_a @ T_a_b."""
    ax, ay, ayaw = a.unbind(-1)
    bx, by, byaw = b.unbind(-1)
    c, s = torch.cos(ayaw), torch.sin(ayaw)
    return torch.stack([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(ayaw + byaw)], -1)


def relative_pose(reference: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Pose of `target` expressed in the frame of `reference`: T_ref^-1 @ T_target.

    reference (..., 3), target (..., 3) -> (..., 3); x forward and y left of the reference robot.
    """
    dx = target[..., 0] - reference[..., 0]
    dy = target[..., 1] - reference[..., 1]
    c, s = torch.cos(reference[..., 2]), torch.sin(reference[..., 2])
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(target[..., 2] - reference[..., 2])], -1)


def transform_points(pose: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Map 2-D points from the robot frame of `pose` to the world. pose (..., 3), points (..., P, 2)."""
    c, s = torch.cos(pose[..., 2:3]), torch.sin(pose[..., 2:3])
    px, py = points[..., 0], points[..., 1]
    return torch.stack([pose[..., 0:1] + c * px - s * py, pose[..., 1:2] + s * px + c * py], -1)
