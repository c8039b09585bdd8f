"""GNM reader, transforms, sample index cache, sample builders and the latent cache."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from drnwm.data import (AnchorSamples, ChunkSamples, DatasetConfig, GNMDataset, LatentCache, OneShotSamples,
                        encode_dataset, get_dataset_config)
from drnwm.data.actions import nwm_action
from drnwm.data.gnm import transform_image
from drnwm.data.testing import make_tiny_dataset
from drnwm.errors import ConfigError, DataError
from drnwm.geometry.se2 import relative_pose


@pytest.fixture
def tiny(tmp_path):
    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=3, length=[12, 20, 9], splits={"train": ["traj_0", "traj_1"], "test": ["traj_2"]})
    return root


def test_dataset_configs():
    assert get_dataset_config("recon").metric_waypoint_spacing == 0.25
    assert get_dataset_config("HuRoN").metric_waypoint_spacing == get_dataset_config("sacson").metric_waypoint_spacing == 0.255
    assert get_dataset_config("tartan_drive").crop_aspect == pytest.approx(4 / 3)
    with pytest.raises(ConfigError):
        get_dataset_config("nope")


def test_reader_poses_frames_splits(tiny):
    ds = GNMDataset(tiny)
    assert ds.config.name == "synthetic" and ds.config.crop_aspect is None and ds.image_size == 16
    assert ds.trajectories() == ["traj_0", "traj_1", "traj_2"]
    assert ds.trajectories("train") == ["traj_0", "traj_1"]
    with open(tiny / "traj_1" / "traj_data.pkl", "rb") as f:
        raw = pickle.load(f)  # our own test file
    p = ds.poses("traj_1")
    assert p.dtype == torch.float64 and p.shape == (20, 3)
    np.testing.assert_array_equal(p[:, :2].numpy(), raw["position"])
    assert ds.num_frames("traj_1") == 20
    f = ds.frame("traj_1", 3)
    assert f.shape == (3, 16, 16) and f.dtype == torch.float32 and f.min() >= -1 and f.max() <= 1
    ref = torch.from_numpy(np.asarray(Image.open(tiny / "traj_1" / "3.jpg").convert("RGB"), dtype=np.float32))
    torch.testing.assert_close(f, ref.permute(2, 0, 1) / 127.5 - 1)
    assert ds.frames("traj_1", [0, 5, 19]).shape == (3, 3, 16, 16)
    with pytest.raises(DataError, match="traj_1.*frame 20"):
        ds.frame("traj_1", 20)
    with pytest.raises(DataError, match="split"):
        ds.trajectories("val")
    # NWM-style splits_dir takes precedence
    sd = tiny.parent / "nwm_splits"
    (sd / "train").mkdir(parents=True)
    (sd / "train" / "traj_names.txt").write_text("traj_2\n")
    assert GNMDataset(tiny, splits_dir=sd).trajectories("train") == ["traj_2"]


def test_crop_resize_transform_and_camera(tmp_path):
    # 20x12 image: centre-crop to 4:3 keeps columns 2..17, then resize to 8x8.
    img = np.zeros((12, 20, 3), np.uint8)
    img[:, :2] = 255
    img[:, 18:] = 255
    out = transform_image(Image.fromarray(img), 4 / 3, 8)
    assert out.shape == (3, 8, 8)
    assert out.max().item() == -1.0  # the white borders were cropped away
    from drnwm.geometry.camera import Camera

    root = tmp_path / "d"
    make_tiny_dataset(root, n_traj=1, length=3, size=(20, 12), camera_json=False)
    cam = Camera(20, 12, 10.0, 10.0, 9.5, 5.5)
    ds = GNMDataset(root, DatasetConfig("x", 0.25, crop_aspect=4 / 3, image_size=8, camera=cam))
    c = ds.camera
    assert (c.width, c.height) == (8, 8)
    # principal point stays at the image centre after a centred crop + resize
    assert c.cx == pytest.approx(3.5) and c.cy == pytest.approx(3.5)
    assert c.fx == pytest.approx(10.0 * 8 / 16) and c.fy == pytest.approx(10.0 * 8 / 12)
    assert GNMDataset(root, get_dataset_config("recon")).camera is None


def test_loader_errors_name_traj_and_frame(tiny):
    (tiny / "traj_0" / "4.jpg").write_bytes(b"not a jpeg")
    (tiny / "traj_1" / "7.jpg").unlink()
    with open(tiny / "traj_2" / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": np.full((9, 2), np.nan), "yaw": np.zeros(9)}, f)
    ds = GNMDataset(tiny)
    with pytest.raises(DataError, match=r"traj_0.*frame 4"):
        ds.frame("traj_0", 4)
    with pytest.raises(DataError, match=r"traj_1.*frame 7"):
        ds.frame("traj_1", 7)
    with pytest.raises(DataError, match="traj_1.*19 frames but 20 poses"):
        ds.num_frames("traj_1")
    with pytest.raises(DataError, match="traj_2.*non-finite"):
        ds.poses("traj_2")


def test_sample_index_cache_reused_and_invalidated(tiny, monkeypatch):
    import drnwm.data.safe_pickle as safe_pickle  # every traj_data.pkl read goes through it

    s1 = OneShotSamples(GNMDataset(tiny), end_margin=4, max_offset=4)
    calls = []
    real = safe_pickle.load
    monkeypatch.setattr(safe_pickle, "load", lambda p: calls.append(p) or real(p))
    s2 = OneShotSamples(GNMDataset(tiny), end_margin=4, max_offset=4)
    assert calls == [] and s2.samples == s1.samples
    assert len(list((tiny / ".drnwm-cache").glob("index-*.json"))) == 1
    # other sampling settings: another cache entry
    OneShotSamples(GNMDataset(tiny), end_margin=5)
    assert len(list((tiny / ".drnwm-cache").glob("index-*.json"))) == 2
    # changing the data invalidates: traj_0 loses its last frames and poses
    raw = real(tiny / "traj_0" / "traj_data.pkl")
    with open(tiny / "traj_0" / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": raw["position"][:10], "yaw": raw["yaw"][:10]}, f)
    for i in (10, 11):
        (tiny / "traj_0" / f"{i}.jpg").unlink()
    s3 = OneShotSamples(GNMDataset(tiny), end_margin=4, max_offset=4)
    assert calls and len(s3) == len(s1) - 2
    assert max(t for tr, t in s3.samples if tr == "traj_0") == 5


def test_oneshot_samples_bounds_actions_and_determinism(tiny):
    ds = GNMDataset(tiny)
    s = OneShotSamples(ds, split="train", end_margin=4, max_offset=6, num_goals=4, seed=3)
    # T=12 -> t in 3..7, T=20 -> t in 3..15
    assert len(s) == 5 + 13
    for i in range(len(s)):
        item = s[i]
        traj, t = s.samples[i]
        T = ds.num_frames(traj)
        assert item["context_idx"].tolist() == [t - 3, t - 2, t - 1, t]
        off = item["target_idx"] - t
        assert off.min() >= max(-6, -t) and off.max() <= min(6, T - t - 1)
        torch.testing.assert_close(item["rel_t"], off.float() / 128)
        p = ds.poses(traj)
        want = nwm_action(relative_pose(p[t].expand(4, 3), p[item["target_idx"]]), 0.25).float()
        torch.testing.assert_close(item["actions"], want)
        assert item["context"].shape == (4, 3, 16, 16) and item["targets"].shape == (4, 3, 16, 16)
        torch.testing.assert_close(item["targets"][0], ds.frame(traj, item["target_idx"][0].item()))
    again = OneShotSamples(ds, split="train", end_margin=4, max_offset=6, seed=3)
    assert all(torch.equal(s[i]["target_idx"], again[i]["target_idx"]) for i in range(len(s)))
    draws = lambda e: [s.set_epoch(e) or s[i]["target_idx"].tolist() for i in range(len(s))]  # noqa: E731
    assert draws(0) != draws(1)


def test_anchor_samples(tiny):
    ds = GNMDataset(tiny)
    s = AnchorSamples(ds, split="train", max_jump=5)
    assert len(s) == (12 - 5 - 3) + (20 - 5 - 3)
    ks = set()
    for e, i in [(e, j) for e in range(3) for j in range(len(s))]:
        s.set_epoch(e)
        item = s[i]
        traj, t = s.samples[i]
        k = item["target_idx"].item() - t
        ks.add(k)
        assert 1 <= k <= 5 and item["target_idx"].item() < ds.num_frames(traj)
        assert item["targets"].shape == (1, 3, 16, 16) and item["rel_t"].item() == pytest.approx(k / 128)
    assert ks == {1, 2, 3, 4, 5}
    s = AnchorSamples(ds, split="train", jumps=[4, 8])
    assert {s[i]["target_idx"].item() - s.samples[i][1] for i in range(len(s))} <= {4, 8}


def test_chunk_samples_indices_and_actions(tiny):
    ds = GNMDataset(tiny)
    s = ChunkSamples(ds, trajectories=["traj_1"], chunk_size=3, context_size=4)
    # c in 3 .. 20-1-4 = 15
    assert [t for _, t in s.samples] == list(range(3, 16))
    item = s[2]
    c = 5
    assert item["context_idx"].tolist() == [2, 3, 4, 5]
    assert item["target_idx"].tolist() == [6, 7, 8] and item["future_idx"].item() == 9
    p = ds.poses("traj_1")
    torch.testing.assert_close(item["poses_targets"], p[[6, 7, 8]])
    torch.testing.assert_close(item["pose_future"], p[9])
    torch.testing.assert_close(item["actions"], nwm_action(relative_pose(p[c].expand(3, 3), p[6:9]), 0.25).float())
    torch.testing.assert_close(item["actions_inv"], nwm_action(relative_pose(p[9].expand(3, 3), p[6:9]), 0.25).float())
    torch.testing.assert_close(item["rel_t"], torch.tensor([1.0, 2, 3]) / 128)
    torch.testing.assert_close(item["rel_t_future"], torch.tensor([-3.0, -2, -1]) / 128)
    torch.testing.assert_close(item["future"], ds.frame("traj_1", 9))
    assert item["targets"].shape == (3, 3, 16, 16)
    # strided: goals c+2, c+4, c+6, future c+8; last valid c = 19 - 8 = 11
    s2 = ChunkSamples(ds, trajectories=["traj_1"], chunk_size=3, strides=[2])
    assert s2.samples[-1][1] == 11
    it = s2[0]
    assert it["target_idx"].tolist() == [5, 7, 9] and it["future_idx"].item() == 11
    from torch.utils.data import DataLoader

    batch = next(iter(DataLoader(s, batch_size=4)))
    assert batch["actions_inv"].shape == (4, 3, 3) and batch["future_idx"].shape == (4,)


class _PoolTokenizer:
    """Trivial tokenizer: 2x2 average pooling (C=3, h=w=S/2)."""

    def __init__(self):
        self.calls = 0

    def encode(self, images, sample=False, generator=None):
        self.calls += 1
        return torch.nn.functional.avg_pool2d(images, 2)

    def config(self):
        return {"name": "avgpool", "factor": 2}


def test_latent_cache_encode_resume_and_samples(tiny):
    ds = GNMDataset(tiny)
    tok = _PoolTokenizer()
    out = encode_dataset(tiny, tok, shard_size=2, batch_size=8, dataset=ds, progress=False)
    shards = sorted(p.name for p in out.glob("shard-*.safetensors"))
    assert shards == ["shard-00000.safetensors", "shard-00001.safetensors"]
    cache = LatentCache(out)
    z = cache.frames("traj_1", [0, 13])
    torch.testing.assert_close(z, torch.nn.functional.avg_pool2d(ds.frames("traj_1", [0, 13]), 2))
    # resume: nothing left to do
    calls = tok.calls
    encode_dataset(tiny, tok, shard_size=2, batch_size=8, dataset=ds, progress=False)
    assert tok.calls == calls
    # a deleted shard is re-encoded, only that one
    (out / "shard-00001.safetensors").unlink()
    encode_dataset(tiny, tok, shard_size=2, batch_size=8, dataset=ds, progress=False)
    assert tok.calls == calls + 2  # traj_2 has 9 frames -> 2 batches of 8
    # samples read latents when a cache is attached
    s = ChunkSamples(ds, trajectories=["traj_1"], latents=LatentCache(out))
    item = s[0]
    assert item["context"].shape == (4, 3, 8, 8) and item["future"].shape == (3, 8, 8)
    # an incompatible transform is refused
    with pytest.raises(DataError, match="transform"):
        OneShotSamples(GNMDataset(tiny, image_size=8), latents=LatentCache(out), end_margin=2)
    with pytest.raises(DataError, match="not in the latent cache"):
        LatentCache(out).frames("nope", [0])


def test_latent_cache_incomplete_is_refused(tiny):
    out = encode_dataset(tiny, _PoolTokenizer(), shard_size=1, progress=False)
    (out / "shard-00002.safetensors").unlink()
    import json

    m = json.loads((out / "manifest.json").read_text())
    m["complete"].remove("shard-00002.safetensors")
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match="incomplete"):
        LatentCache(out)


def test_encode_cli_with_stub_tokenizer(tiny, monkeypatch, tmp_path):
    import drnwm.tokenizers as tokenizers
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    seen = []
    monkeypatch.setattr(tokenizers, "build_tokenizer", lambda cfg: seen.append(cfg) or _PoolTokenizer(), raising=False)
    out = tmp_path / "cache"
    r = CliRunner().invoke(build_app(), ["data", "encode", str(tiny), "--tokenizer", "pixel", "--out", str(out),
                                         "--shard-size", "2", "--batch-size", "4"])
    assert r.exit_code == 0, r.output
    assert seen == [{"name": "pixel", "space_to_depth": 1}]
    assert LatentCache(out).frames("traj_2", [8]).shape == (1, 3, 8, 8)
    r = CliRunner().invoke(build_app(), ["data", "encode", str(tiny), "--tokenizer", "sd-vae"])
    assert r.exit_code != 0 and "--vae-path" in str(r.exception or r.output)


def test_trajectory_folders_get_the_umask_modes_and_their_extra_files(tmp_path):
    import os
    import stat

    from drnwm.data import layout

    old = os.umask(0o027)
    try:
        folder = layout.write_trajectory(tmp_path, "t", [b"jpeg0", b"jpeg1"], np.zeros((2, 2)), np.zeros(2),
                                         extra_files={"source.json": b"{}\n"})
    finally:
        os.umask(old)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o750  # a plain mkdir's mode, not mkdtemp's 0700
    assert stat.S_IMODE((folder / layout.POSE_FILE).stat().st_mode) == 0o640
    assert (folder / "source.json").read_bytes() == b"{}\n" and len(layout.read_poses(folder / layout.POSE_FILE)) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["t"]  # no temp folder left
    for bad in ("0.jpg", layout.POSE_FILE, "../x", ""):
        with pytest.raises(ValueError, match="extra file"):
            layout.write_trajectory(tmp_path, "u", [b"j"], np.zeros((1, 2)), np.zeros(1), extra_files={bad: b""})
