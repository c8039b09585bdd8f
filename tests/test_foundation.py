"""SE(2) composition, camera chain and projection, atomic writes, and the CLI shell."""

import math
import os
import re

import pytest
import torch

from drnwm.geometry import camera as cam
from drnwm.geometry import se2
from drnwm.utils.io import atomic_open, atomic_write_json


def test_relative_pose_matches_explicit_matrices():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(16, 3, generator=g, dtype=torch.float64) * 10 - 5
    b = torch.rand(16, 3, generator=g, dtype=torch.float64) * 10 - 5
    expected = se2.matrix_to_se2(torch.linalg.inv(se2.se2_to_matrix(a)) @ se2.se2_to_matrix(b))
    torch.testing.assert_close(se2.relative_pose(a, b), expected)
    torch.testing.assert_close(se2.se2_compose(a, se2.relative_pose(a, b)), se2.matrix_to_se2(se2.se2_to_matrix(b)))
    torch.testing.assert_close(se2.se2_compose(a, se2.se2_inverse(a)), torch.zeros_like(a), atol=1e-12, rtol=0)


def test_wrap_angle_range():
    x = torch.linspace(-20, 20, 1001, dtype=torch.float64)
    w = se2.wrap_angle(x)
    assert (w >= -math.pi).all() and (w < math.pi).all()
    torch.testing.assert_close(torch.cos(w), torch.cos(x))


def test_camera_axes_and_projection_roundtrip():
    c = cam.Camera.from_fov(64, 48, 90.0, mount_height=0.5, pitch=0.1)
    pose = torch.tensor([1.0, 2.0, 0.7], dtype=torch.float64)
    # A point straight ahead of the robot at camera height projects to the principal column.
    ahead = torch.tensor([[1.0 + 5 * math.cos(0.7), 2.0 + 5 * math.sin(0.7), 0.5]], dtype=torch.float64)
    uv, z = cam.project_points(ahead, pose, cam.Camera.from_fov(64, 48, 90.0, mount_height=0.5))
    assert abs(uv[0, 0].item() - 31.5) < 1e-9 and abs(uv[0, 1].item() - 23.5) < 1e-9 and z.item() > 0
    # A point to the robot's left appears left of centre (u smaller); one above appears higher (v smaller).
    left = ahead + torch.tensor([[-math.sin(0.7), math.cos(0.7), 0.0]], dtype=torch.float64)
    up = ahead + torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    c0 = cam.Camera.from_fov(64, 48, 90.0, mount_height=0.5)
    assert cam.project_points(left, pose, c0)[0][0, 0] < 31.5
    assert cam.project_points(up, pose, c0)[0][0, 1] < 23.5
    # Round trip through backprojection with pitch.
    pts = torch.randn(100, 3, dtype=torch.float64) + torch.tensor([4.0, 5.0, 0.5], dtype=torch.float64)
    uv, z = cam.project_points(pts, pose, c)
    torch.testing.assert_close(cam.backproject(uv, z, pose, c), pts)


def test_relative_camera_transform_consistent():
    c = cam.Camera.from_fov(32, 32, 80.0)
    p1 = torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    p2 = torch.tensor([1.0, 0.5, -0.2], dtype=torch.float64)
    X = torch.randn(10, 3, dtype=torch.float64) + 5
    T21 = cam.relative_camera_transform(p1, p2, c)
    x1 = X @ cam.world_to_camera(p1, c)[:3, :3].T + cam.world_to_camera(p1, c)[:3, 3]
    x2 = X @ cam.world_to_camera(p2, c)[:3, :3].T + cam.world_to_camera(p2, c)[:3, 3]
    torch.testing.assert_close(x1 @ T21[:3, :3].T + T21[:3, 3], x2)


def test_camera_resized_keeps_rays():
    c = cam.Camera.from_fov(224, 224, 90.0)
    small = c.resized(64, 64)
    pose = torch.zeros(3, dtype=torch.float64)
    pts = torch.tensor([[3.0, 0.4, 0.9], [5.0, -1.0, 0.1]], dtype=torch.float64)
    uv_big, _ = cam.project_points(pts, pose, c)
    uv_small, _ = cam.project_points(pts, pose, small)
    torch.testing.assert_close(uv_small, (uv_big + 0.5) * 64 / 224 - 0.5)


def test_atomic_write_leaves_old_file_on_error(tmp_path):
    target = tmp_path / "x.json"
    atomic_write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(target, "w") as f:
            f.write("partial")
            raise RuntimeError("killed")
    assert target.read_text().strip().startswith("{")
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_cli_help_lists_commands():
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    result = CliRunner().invoke(build_app(), ["--help"])
    assert result.exit_code == 0, result.output
    # Every command of the package is listed (a command module left out of cli.COMMAND_MODULES
    # would just vanish from --help).
    panel = result.output[result.output.index("Commands"):]
    listed = set(re.findall(r"^\W (\w[\w-]*)\s", panel, flags=re.M))
    assert listed == {"version", "convert-nwm", "train", "rollout", "plan", "plan-compare", "ablate", "demo", "world", "data",
                      "masks", "eval", "tokenizer", "probe", "serve"}, result.output
