"""Pinhole camera mounted on a ground robot, and the SE(2) -> SE(3) chain from robot pose to camera.

Frames (docs/conventions.md):
- world: x, y on the ground plane, z up (metres).
- robot: origin on the ground under the robot, x forward, y left, z up; pose (x, y, yaw) in world.
- camera: OpenCV axes, x right, y down, z forward (optical axis); mounted `mount_height` above
  the ground, `mount_forward` ahead of the robot origin, pitched down by `pitch` radians.
- pixels: (u, v) = (column, row), the centre of pixel (row i, column j) is (u, v) = (j, i), so an
  image spans u in [-0.5, W - 0.5]. u = fx * X / Z + cx, v = fy * Y / Z + cy.
- T_a_b is a (..., 4, 4) matrix mapping points in frame b to frame a.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch

from drnwm.utils.config import strict_from_dict


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    mount_height: float = 0.5
    mount_forward: float = 0.0
    pitch: float = 0.0

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, **mount) -> "Camera":
        """Square pixels, principal point at the image centre, horizontal field of view in degrees."""
        fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return cls(width, height, fx, fx, (width - 1) / 2, (height - 1) / 2, **mount)

    def K(self, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """(3, 3) intrinsic matrix."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device
        )

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized (not cropped) to width x height."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres at integers: u' + 0.5 = s (u + 0.5).
        return replace(
            self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return strict_from_dict(cls, d, "camera", error=ValueError)  # camera.json readers catch ValueError


def _rotation_robot_camera(pitch: float, dtype, device) -> torch.Tensor:
    """(3, 3) R_robot_cam: columns are the camera axes expressed in the robot frame."""
    c, s = math.cos(pitch), math.sin(pitch)
    x_cam = [0.0, -1.0, 0.0]  # right = -left
    z_cam = [c, 0.0, -s]  # forward, pitched down
    y_cam = [-s, 0.0, -c]  # z x x: down (for pitch 0)
    return torch.tensor([x_cam, y_cam, z_cam], dtype=dtype, device=device).T


def camera_to_world(pose: torch.Tensor, camera: Camera) -> torch.Tensor:
    """T_world_cam (..., 4, 4) for robot poses (..., 3)."""
    dtype, device = pose.dtype, pose.device
    x, y, yaw = pose.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    r_world_robot = torch.stack(
        [torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1), torch.stack([zero, zero, one], -1)], -2
    )
    r_world_cam = r_world_robot @ _rotation_robot_camera(camera.pitch, dtype, device)
    t_robot_cam = torch.tensor([camera.mount_forward, 0.0, camera.mount_height], dtype=dtype, device=device)
    t_world_cam = (r_world_robot @ t_robot_cam.unsqueeze(-1)).squeeze(-1) + torch.stack([x, y, zero], -1)
    out = torch.zeros(pose.shape[:-1] + (4, 4), dtype=dtype, device=device)
    out[..., :3, :3] = r_world_cam
    out[..., :3, 3] = t_world_cam
    out[..., 3, 3] = 1.0
    return out


def world_to_camera(pose: torch.Tensor, camera: Camera) -> torch.Tensor:
    """T_cam_world (..., 4, 4) for robot poses (..., 3)."""
    return invert_rigid(camera_to_world(pose, camera))


def invert_rigid(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4)."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def relative_camera_transform(pose_1: torch.Tensor, pose_2: torch.Tensor, camera: Camera) -> torch.Tensor:
    """T_2_1 (..., 4, 4): maps points in camera-1 coordinates (robot at pose_1) to camera-2 coordinates.

    This is the `T_1_to_2` that `fundamental_from_poses` takes: X2 = R X1 + t.
    """
    return world_to_camera(pose_2, camera) @ camera_to_world(pose_1, camera)


def project_points(points_world: torch.Tensor, pose: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact pinhole projection.

    points_world (..., P, 3), pose (..., 3) -> uv (..., P, 2) pixels, depth (..., P) = camera z.
    Points with depth <= 0 are behind the camera; their uv is meaningless (check depth).
    """
    T = world_to_camera(pose, camera)
    pc = points_world @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    z = pc[..., 2]
    safe_z = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    u = camera.fx * pc[..., 0] / safe_z + camera.cx
    v = camera.fy * pc[..., 1] / safe_z + camera.cy
    return torch.stack([u, v], -1), z


def backproject(uv: torch.Tensor, depth: torch.Tensor, pose: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Inverse of `project_points`: uv (..., P, 2) pixels, depth (..., P) camera z, pose (..., 3)
    -> points_world (..., P, 3)."""
    x = (uv[..., 0] - camera.cx) / camera.fx * depth
    y = (uv[..., 1] - camera.cy) / camera.fy * depth
    pc = torch.stack([x, y, depth], -1)
    T = camera_to_world(pose, camera)
    return pc @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
