"""Mask cache (`drnwm masks build`), its reader, resumability, and `drnwm masks show`."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from drnwm.masks.cache import MaskCache, build_cache, pack, triplets, unpack


def write_dataset(root, n_traj=2, frames=9, size=224):
    """A tiny GNM-format dataset rendered from the synthetic world (written here so this test does
    not depend on the world's dataset writer)."""
    scene = pytest.importorskip("drnwm.synthetic.scene")
    world, cam = scene.World.from_seed(0), scene.default_camera(size)
    names = []
    for k in range(n_traj):
        name = f"traj_{k}"
        i = np.arange(frames)
        yaw = 0.06 * i * (1 if k == 0 else -1)
        x = np.cumsum(0.15 * np.cos(yaw)) - 0.15
        y = np.cumsum(0.15 * np.sin(yaw))
        poses = np.stack([x, y, yaw], -1)
        (root / name).mkdir(parents=True)
        rgb, _ = world.render_many(poses, cam, supersample=1)
        for j in range(frames):
            Image.fromarray(rgb[j]).save(root / name / f"{j}.jpg", quality=95)
        with open(root / name / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": poses[:, :2].copy(), "yaw": poses[:, 2].copy()}, f)
        names.append(name)
    (root / "camera.json").write_text(json.dumps({"dataset": "synthetic", "camera": cam.to_dict(), "fps": 4,
                                                  "metric_waypoint_spacing": 0.25, "image_size": [size, size]}))
    for split in ("train", "test"):
        (root / "splits" / split).mkdir(parents=True)
        (root / "splits" / split / "traj_names.txt").write_text("\n".join(names) + "\n")
    return names


def test_triplets_and_packing():
    t = triplets(9, chunk=3)
    assert t == [(3, 4, 7), (3, 5, 7), (3, 6, 7), (4, 5, 8), (4, 6, 8), (4, 7, 8)]
    m = torch.rand(3, 196, 196) > 0.5
    assert torch.equal(unpack(pack(m), 196), m)


def test_build_read_resume_and_cli(tmp_path):
    data = tmp_path / "ds"
    names = write_dataset(data)
    folder = build_cache(data, tmp_path / "cache", source="poses", workers=1, progress=False)
    cache = MaskCache(folder)
    assert len(cache) == 12 and (names[0], 3, 5) in cache
    M_past, M_fut, r = cache.get(names[0], 3, 5)
    assert M_past.shape == (196, 196) and M_past.dtype == torch.bool and M_past.any(1).all()
    assert 0.0 <= r <= 1.0
    # Resumable: a finished shard is not rewritten; a missing one is rebuilt.
    shard = folder / f"{names[0]}.safetensors"
    mtime = shard.stat().st_mtime_ns
    (folder / f"{names[1]}.safetensors").unlink()
    assert build_cache(data, tmp_path / "cache", source="poses", workers=1, progress=False) == folder
    assert shard.stat().st_mtime_ns == mtime and len(MaskCache(folder)) == 12
    # Different settings -> a different keyed folder.
    from drnwm.cli import build_app

    runner = CliRunner()
    res = runner.invoke(build_app(), ["masks", "build", "--data", str(data), "--source", "matches",
                                      "--workers", "2", "--out", str(tmp_path / "cache")])
    assert res.exit_code == 0, res.output
    assert len([p for p in (tmp_path / "cache").iterdir() if p.is_dir()]) == 2
    png = tmp_path / "show.png"
    res = runner.invoke(build_app(), ["masks", "show", "--data", str(data), "--traj", names[0], "--past", "3",
                                      "--goal", "5", "--future", "7", "--out", str(png)])
    assert res.exit_code == 0, res.output
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"


def test_mask_config_key_survives_the_removal_of_the_unused_tau_match():
    """tau_match was validated but never used and is gone; caches built before keep their key (the
    hash still holds its old default) and an old stored dict with it still loads."""
    from drnwm.masks.epipolar import MaskConfig

    assert MaskConfig().key() == "b55cf0cf2bf03b5c"  # the key of the defaults before the removal
    old = {**MaskConfig().to_dict(), "tau_match": 0.8}
    assert "tau_match" not in MaskConfig().to_dict() and MaskConfig.from_dict(old).key() == MaskConfig().key()
