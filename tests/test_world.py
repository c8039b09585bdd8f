"""Synthetic world: exact geometry, texture richness, trajectories, dataset layout, determinism."""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from drnwm.geometry.camera import backproject
from drnwm.synthetic import BOX, CYLINDER, GROUND, SKY, WALL, World, default_camera, generate_dataset, project
from drnwm.synthetic.trajectory import A_MAX, DT, MARGIN, ROBOT_RADIUS, V_MAX, W_MAX


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_seed(1)


def _load_pickle(path: Path):
    try:
        from drnwm.data import safe_pickle

        return safe_pickle.load(path)
    except ImportError:  # restricted fallback: numpy arrays and plain containers only
        class _Restricted(pickle.Unpickler):
            def find_class(self, module, name):
                if module.startswith("numpy") and name in {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}:
                    return super().find_class(module, name)
                raise pickle.UnpicklingError(f"{module}.{name} not allowed")

        with open(path, "rb") as f:
            return _Restricted(f).load()


def test_depth_and_project_agree_on_every_surface_kind(world):
    cam = default_camera(48)
    poses = world.sample_trajectory(40, np.random.default_rng(3))[::8]
    seen = set()
    for pose in poses:
        hits = world.hits(pose, cam)
        rgb, depth = world.render(pose, cam)
        assert rgb.shape == (48, 48, 3) and rgb.dtype == np.uint8 and depth.dtype == np.float32
        np.testing.assert_array_equal(np.isinf(depth), hits.kind == SKY)
        finite = np.isfinite(depth)
        v, u = np.nonzero(finite)
        uv = torch.tensor(np.stack([u, v], -1), dtype=torch.float64)
        pose_t = torch.tensor(pose)
        pts = backproject(uv, torch.tensor(depth[finite], dtype=torch.float64), pose_t, cam)
        uv2, z = project(pts, pose_t, cam)
        assert (uv2 - uv).abs().max() < 1e-3
        np.testing.assert_allclose(z.numpy(), depth[finite], rtol=1e-6)
        # The back-projected point lies on the surface that the ray hit.
        p, kind, idx = pts.numpy(), hits.kind[finite], hits.index[finite]
        tol = 1e-4 * np.maximum(1.0, depth[finite])
        g = kind == GROUND
        assert np.all(np.abs(p[g, 2]) < tol[g])
        wl = kind == WALL
        half = world.params.arena_size / 2
        assert np.all(np.abs(np.abs(p[wl, :2]).max(-1) - half) < tol[wl])
        for i, (x0, y0, x1, y1, h) in enumerate(world.boxes):
            m = (kind == BOX) & (idx == i)
            dist = np.stack([np.abs(p[m, 0] - x0), np.abs(p[m, 0] - x1), np.abs(p[m, 1] - y0),
                             np.abs(p[m, 1] - y1), np.abs(p[m, 2] - h)], -1).min(-1)
            assert np.all(dist < tol[m])
        for i, (cx, cy, r, h) in enumerate(world.cylinders):
            m = (kind == CYLINDER) & (idx == i)
            side = np.abs(np.hypot(p[m, 0] - cx, p[m, 1] - cy) - r)
            assert np.all(np.minimum(side, np.abs(p[m, 2] - h)) < tol[m])
        seen |= set(np.unique(hits.kind).tolist())
    assert {SKY, GROUND, WALL} <= seen and (BOX in seen or CYLINDER in seen)


def test_sift_finds_hundreds_of_matches_between_neighbouring_frames(world):
    cam = default_camera(224)
    poses = world.sample_trajectory(80, np.random.default_rng(1))
    rgb, _ = world.render_many(poses[[10, 11, 30, 31]], cam)
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher()
    for a, b in ((0, 1), (2, 3)):
        _, da = sift.detectAndCompute(cv2.cvtColor(rgb[a], cv2.COLOR_RGB2GRAY), None)
        _, db = sift.detectAndCompute(cv2.cvtColor(rgb[b], cv2.COLOR_RGB2GRAY), None)
        good = [m for m, n in matcher.knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
        assert len(good) >= 200, len(good)


def test_trajectories_are_smooth_safe_and_varied(world):
    stops = turns = 0
    for i in range(6):
        p = world.sample_trajectory(80, np.random.default_rng([7, i]))
        assert p.shape == (80, 3) and p.dtype == np.float64
        assert np.all(world.clearance(p[:, :2]) >= ROBOT_RADIUS + MARGIN - 1e-6)
        assert np.all(np.abs(p[:, :2]) < world.params.arena_size / 2)
        assert np.all((p[:, 2] >= -np.pi) & (p[:, 2] < np.pi))
        speed = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) / DT
        yaw_rate = np.abs((np.diff(p[:, 2]) + np.pi) % (2 * np.pi) - np.pi) / DT
        assert speed.max() <= V_MAX + 1e-6 and yaw_rate.max() <= W_MAX + 1e-6
        assert np.abs(np.diff(speed)).max() / DT <= A_MAX + 0.05  # chord speeds: tiny slack for arcs
        # Forward motion only: displacement along the mean heading is never negative.
        heading = p[:-1, 2] + 0.5 * np.diff(np.unwrap(p[:, 2]))
        step = np.diff(p[:, :2], axis=0)
        assert np.all(step[:, 0] * np.cos(heading) + step[:, 1] * np.sin(heading) >= -1e-9)
        stopped = speed < 0.05
        stops += bool(np.any(stopped[4:-1] & stopped[5:]))
        turns += bool(yaw_rate.max() > 0.3)
        assert speed.max() > 0.5
    assert stops == 6 and turns == 6
    again = world.sample_trajectory(80, np.random.default_rng([7, 0]))
    np.testing.assert_array_equal(again, world.sample_trajectory(80, np.random.default_rng([7, 0])))


def test_seeds_give_different_worlds_and_same_seed_same_world():
    cam = default_camera(32)
    pose = np.array([0.0, 0.0, 0.3])
    a, b, c = World.from_seed(5), World.from_seed(5), World.from_seed(6)
    np.testing.assert_array_equal(a.render(pose, cam)[0], b.render(pose, cam)[0])
    assert not np.array_equal(a.boxes, c.boxes)
    assert np.abs(a.render(pose, cam)[0].astype(int) - c.render(pose, cam)[0].astype(int)).mean() > 10


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_generate_dataset_layout_and_determinism(tmp_path):
    kw = dict(trajectories=3, frames=6, size=16, seed=4, test_fraction=0.34, progress=False)
    s = generate_dataset(tmp_path / "a", **kw)
    generate_dataset(tmp_path / "b", **kw)
    da, db = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert da == db
    root = tmp_path / "a"
    names = [f"traj_{i:04d}" for i in range(3)]
    expected = {"camera.json", "world.json", "splits/train/traj_names.txt", "splits/val/traj_names.txt",
                "splits/test/traj_names.txt"}
    expected |= {f"{n}/{i}.jpg" for n in names for i in range(6)} | {f"{n}/traj_data.pkl" for n in names}
    assert set(da) == expected
    train = (root / "splits/train/traj_names.txt").read_text().split()
    val = (root / "splits/val/traj_names.txt").read_text().split()
    test = (root / "splits/test/traj_names.txt").read_text().split()
    assert sorted(train + val + test) == names and len(test) == 1 and s["test"] == 1 and len(val) == s["val"] == 1
    traj = _load_pickle(root / "traj_0000" / "traj_data.pkl")
    assert set(traj) == {"position", "yaw"}
    assert traj["position"].shape == (6, 2) and traj["position"].dtype == np.float64
    assert traj["yaw"].shape == (6,) and traj["yaw"].dtype == np.float64
    from PIL import Image

    assert Image.open(root / "traj_0000" / "0.jpg").size == (16, 16)
    w = World.load(root)
    assert w.camera == default_camera(16)
    np.testing.assert_array_equal(w.boxes, World.from_seed(4).boxes)
    # The stored frames are the renders of the stored poses (up to JPEG).
    pose = np.array([*traj["position"][2], traj["yaw"][2]])
    rgb, _ = w.render(pose, w.camera)
    jpg = np.asarray(Image.open(root / "traj_0000" / "2.jpg").convert("RGB")).astype(int)
    assert np.abs(jpg - rgb.astype(int)).mean() < 12
