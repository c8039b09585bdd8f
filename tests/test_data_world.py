"""GNM round trip on a generated synthetic world: the reader sees the rendered poses and images."""

from __future__ import annotations

import pytest
import torch

world = pytest.importorskip("drnwm.synthetic")


def test_gnm_round_trip_on_generated_world(tmp_path):
    from drnwm.data import ChunkSamples, GNMDataset

    out = tmp_path / "world"
    world.generate_dataset(out, trajectories=2, frames=10, size=32, seed=0, test_fraction=0.5, progress=False)
    ds = GNMDataset(out)
    assert ds.config.name == "synthetic" and ds.config.crop_aspect is None and ds.image_size == 32
    assert ds.config.metric_waypoint_spacing == pytest.approx(world.METRIC_WAYPOINT_SPACING)
    assert ds.camera is not None and (ds.camera.width, ds.camera.height) == (32, 32)
    trajs = ds.trajectories()
    assert sorted(ds.trajectories("train") + ds.trajectories("test")) == trajs and len(trajs) == 2
    w = world.World.load(out)
    traj = trajs[0]
    poses = ds.poses(traj)
    assert poses.shape == (10, 3) and ds.num_frames(traj) == 10
    rgb, _ = w.render(poses[4].numpy(), ds.camera)
    want = torch.from_numpy(rgb).permute(2, 0, 1).float() / 127.5 - 1
    got = ds.frame(traj, 4)
    assert (got - want).abs().mean() < 0.05  # JPEG tolerance (mean abs error in [-1, 1] units)
    item = ChunkSamples(ds, trajectories=[traj])[0]
    assert item["future_idx"].item() == 7 and item["context"].shape == (4, 3, 32, 32)
