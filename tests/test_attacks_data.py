"""Attacks on the data surfaces: RECON / rosbag import (names, ownership of trajectory folders,
camera.json, yaw shape), latent shards, `world generate --out` and `--spacing-override`.
Each test is written as an attack: it states what must not happen to the user's data."""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from drnwm.data import safe_pickle
from drnwm.errors import ConfigError, DataError, DrnwmError

SIZE = (32, 24)


def _jpeg(value: int) -> bytes:
    return cv2.imencode(".jpg", np.full((48, 64, 3), value, np.uint8))[1].tobytes()


def _write_recon(path: Path, n: int, seed: int, yaw_shape: tuple[int, ...] | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.uniform(0, 0.3, (n, 3)), axis=0)
    yaw = rng.uniform(-3, 3, yaw_shape or (n,))
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f["jackal/position"] = pos
        f["jackal/yaw"] = yaw
        ds = f.create_dataset("images/rgb_left", (n,), dtype=h5py.vlen_dtype(np.dtype("uint8")))
        for i in range(n):
            ds[i] = np.frombuffer(_jpeg(20 * i + 10), np.uint8)
    return pos[:, :2]


def _import(raw, out, **kw) -> dict:
    from drnwm.data.ingest.recon import import_recon

    return import_recon([raw], out, SIZE, progress=False, **kw)


def _position(out: Path, name: str) -> np.ndarray:
    return safe_pickle.load(out / name / "traj_data.pkl")["position"]


def _skipped(summary: dict) -> dict[str, str]:
    return {Path(s["input"]).name: s["reason"] for s in summary["skipped"]}


def _main(monkeypatch, capsys, *args: str) -> tuple[int, str]:
    from drnwm.cli import main

    monkeypatch.setattr(sys, "argv", ["drnwm", *args])
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


# ----------------------------------------------------------------------------- S6: import names

def test_recon_file_named_splits_does_not_delete_the_datasets_splits(tmp_path):
    from drnwm.data.ingest.split import make_split

    out = tmp_path / "recon"
    for i in range(3):
        _write_recon(tmp_path / "a" / f"jackal_{i}.hdf5", 9, i)
    _import(tmp_path / "a", out)
    make_split(out, 0.34, 0)
    before = {p.relative_to(out): p.read_bytes() for p in (out / "splits").rglob("*") if p.is_file()}
    _write_recon(tmp_path / "b" / "splits.hdf5", 9, 7)
    _write_recon(tmp_path / "b" / "camera.h5", 9, 8)  # "camera" is fine: camera.json is not touched
    summary = _import(tmp_path / "b", out)
    after = {p.relative_to(out): p.read_bytes() for p in (out / "splits").rglob("*") if p.is_file()}
    assert after == before and before
    assert "reserved" in _skipped(summary)["splits.hdf5"]
    assert (out / "camera" / "traj_data.pkl").is_file()
    # a name the dataset hides (".x" folders are not trajectories) is refused, not imported invisibly
    _write_recon(tmp_path / "c" / ".hidden.hdf5", 9, 9)
    assert "reserved" in _skipped(_import(tmp_path / "c", out))[".hidden.hdf5"]


def test_recon_second_batch_with_the_same_file_name_does_not_replace_the_first(tmp_path):
    out = tmp_path / "recon"
    first = _write_recon(tmp_path / "batch1" / "jackal_0.hdf5", 9, 0)
    _write_recon(tmp_path / "batch2" / "jackal_0.hdf5", 9, 1)  # another recording, same file name
    _import(tmp_path / "batch1", out)
    summary = _import(tmp_path / "batch2", out)
    assert summary["trajectories"] == 0
    assert "another input" in _skipped(summary)["jackal_0.hdf5"]
    np.testing.assert_allclose(_position(out, "jackal_0"), first)
    again = _import(tmp_path / "batch1", out)
    assert again["reused_inputs"] == 1 and again["trajectories"] == 1
    np.testing.assert_allclose(_position(out, "jackal_0"), first)
    # the same recording copied elsewhere is the same source: accepted
    (tmp_path / "batch3").mkdir()
    shutil.copy(tmp_path / "batch1" / "jackal_0.hdf5", tmp_path / "batch3" / "jackal_0.hdf5")
    assert _import(tmp_path / "batch3", out)["trajectories"] == 1
    np.testing.assert_allclose(_position(out, "jackal_0"), first)


def test_recon_rerun_is_not_already_done_when_the_folder_holds_another_files_trajectory(tmp_path):
    out1, out2 = tmp_path / "out1", tmp_path / "out2"
    first = _write_recon(tmp_path / "batch1" / "jackal_0.hdf5", 9, 0)
    _write_recon(tmp_path / "batch2" / "jackal_0.hdf5", 9, 1)
    _import(tmp_path / "batch1", out1)
    _import(tmp_path / "batch2", out2)
    shutil.rmtree(out1 / "jackal_0")
    shutil.copytree(out2 / "jackal_0", out1 / "jackal_0")  # out1's folder now holds batch 2's recording
    summary = _import(tmp_path / "batch1", out1)
    assert summary["reused_inputs"] == 0  # never "already done" on another file's trajectory
    assert "another input" in _skipped(summary)["jackal_0.hdf5"]
    assert not np.allclose(_position(out1, "jackal_0"), first)  # refused, not silently replaced either


def test_recon_import_does_not_replace_a_trajectory_folder_it_did_not_write(tmp_path):
    from drnwm.data.testing import make_tiny_dataset

    out = tmp_path / "mixed"
    make_tiny_dataset(out, n_traj=1, length=9, size=(16, 16), camera_json=False)  # traj_0, written by hand
    before = (out / "traj_0" / "traj_data.pkl").read_bytes()
    _write_recon(tmp_path / "raw" / "traj_0.hdf5", 9, 0)
    summary = _import(tmp_path / "raw", out)
    assert summary["trajectories"] == 0 and "not written by" in _skipped(summary)["traj_0.hdf5"]
    assert (out / "traj_0" / "traj_data.pkl").read_bytes() == before


def test_rosbag_second_batch_with_the_same_folder_and_bag_names_does_not_replace_the_first(tmp_path):
    from test_ingest import _write_bag

    from drnwm.data.ingest.rosbag import import_rosbags

    out = tmp_path / "sacson"
    _write_bag(tmp_path / "b1" / "d" / "x.bag", "/odometry", "/fisheye_image/compressed", "compressed", duration=3.0)
    _write_bag(tmp_path / "b2" / "d" / "x.bag", "/odometry", "/fisheye_image/compressed", "compressed", duration=2.5)
    import_rosbags([tmp_path / "b1"], out, "sacson", size=SIZE, progress=False)
    first = _position(out, "d_x_0")
    summary = import_rosbags([tmp_path / "b2"], out, "sacson", size=SIZE, progress=False)
    assert summary["trajectories"] == 0 and "another input" in _skipped(summary)["x.bag"]
    np.testing.assert_array_equal(_position(out, "d_x_0"), first)


def test_camera_json_with_other_settings_is_refused_unless_overwrite(tmp_path):
    from drnwm.data.ingest.rosbag import import_rosbags

    out = tmp_path / "ds"
    out.mkdir()
    theirs = {"dataset": "scand", "camera": None, "fps": 4, "metric_waypoint_spacing": 0.38}
    (out / "camera.json").write_text(json.dumps(theirs))
    _write_recon(tmp_path / "raw" / "jackal_0.hdf5", 9, 0)
    with pytest.raises(DataError, match="camera.json"):
        _import(tmp_path / "raw", out)
    assert json.loads((out / "camera.json").read_text()) == theirs
    assert not (out / "jackal_0").exists()  # refused before any work
    with pytest.raises(DataError, match="camera.json"):  # the rosbag importer shares the rule
        import_rosbags([tmp_path / "none.bag"], out, "sacson", size=SIZE, progress=False)
    assert json.loads((out / "camera.json").read_text()) == theirs
    _import(tmp_path / "raw", out, overwrite_camera=True)
    assert json.loads((out / "camera.json").read_text())["metric_waypoint_spacing"] == 0.25
    _import(tmp_path / "raw", out)  # identical now: fine


# ----------------------------------------------------------------------------- M: RECON yaw shape

def test_recon_yaw_of_shape_t_by_3_is_refused(tmp_path):
    _write_recon(tmp_path / "raw" / "bad.hdf5", 9, 0, yaw_shape=(9, 3))
    _write_recon(tmp_path / "raw" / "col.hdf5", 9, 1, yaw_shape=(9, 1))  # (T, 1): one yaw per frame
    out = tmp_path / "recon"
    summary = _import(tmp_path / "raw", out)
    reason = _skipped(summary)["bad.hdf5"]
    assert "jackal/yaw" in reason and "(9, 3)" in reason
    assert not (out / "bad").exists()
    assert summary["trajectories"] == 1 and (out / "col" / "traj_data.pkl").is_file()


# ----------------------------------------------------------------------------- M: latent shards

def _pixel():
    from drnwm.tokenizers import build_tokenizer

    return build_tokenizer({"name": "pixel", "space_to_depth": 2})


def _readable(path: Path) -> bool:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return bool(list(f.keys()))
    except (OSError, SafetensorError):
        return False


def test_truncated_latent_shard_on_disk_is_detected_and_re_encoded(tmp_path):
    from drnwm.data.latent_cache import LatentCache, encode_dataset
    from drnwm.data.testing import make_tiny_dataset

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=2, length=6, size=(16, 16))
    lat = encode_dataset(root, _pixel(), out=tmp_path / "lat", shard_size=1, progress=False)
    shard = lat / "shard-00000.safetensors"
    shard.write_bytes(shard.read_bytes()[:-100])
    with pytest.raises(DataError, match="shard-00000"):
        LatentCache(lat)
    encode_dataset(root, _pixel(), out=lat, shard_size=1, progress=False)
    assert _readable(shard)
    assert LatentCache(lat).latents("traj_0").shape[0] == 6


def test_a_short_written_latent_shard_is_not_recorded_as_complete(tmp_path, monkeypatch):
    import drnwm.data.latent_cache as lc
    from drnwm.data.testing import make_tiny_dataset
    from drnwm.utils.io import atomic_write_bytes

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=2, length=6, size=(16, 16))

    def short_write(path, tensors, metadata=None):  # a file system that loses the tail of a write
        from safetensors.torch import save

        atomic_write_bytes(path, save({k: v.contiguous() for k, v in tensors.items()}, metadata=metadata)[:-64])

    monkeypatch.setattr(lc, "atomic_save_safetensors", short_write)
    with pytest.raises(DrnwmError, match="shard-00000"):
        lc.encode_dataset(root, _pixel(), out=tmp_path / "lat", shard_size=1, progress=False)
    manifest = json.loads((tmp_path / "lat" / "manifest.json").read_text())
    assert manifest["complete"] == []


# ----------------------------------------------------------------------------- M: world generate --out

@pytest.mark.parametrize("under", ["file/sub", "file"])
def test_world_generate_out_under_a_file_is_a_one_line_error(tmp_path, monkeypatch, capsys, under):
    (tmp_path / "file").write_text("not a folder")
    code, err = _main(monkeypatch, capsys, "world", "generate", "--out", str(tmp_path / under),
                      "--trajectories", "1", "--frames", "2", "--size", "8", "--no-progress")
    assert code == 2 and err.startswith("error:") and "Traceback" not in err, err
    assert "file" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "file").read_text() == "not a folder"


# ----------------------------------------------------------------------------- M: --spacing-override

@pytest.mark.parametrize("bad", [0.0, -0.25, math.nan, math.inf])
def test_spacing_override_must_be_a_positive_finite_number(tmp_path, bad):
    from drnwm.models import CDiT, cdit_config, save_pretrained
    from drnwm.rollout.factory import load_world_model
    from drnwm.rollout.model import ModelWorldModel

    model = CDiT(cdit_config("CDiT-micro", input_size=8, in_channels=3))
    save_pretrained(model, tmp_path / "m", extra_config={"dataset": {"metric_waypoint_spacing": 0.25, "image_size": 8}})
    with pytest.raises(ConfigError, match="spacing-override"):
        ModelWorldModel.from_pretrained(tmp_path / "m", spacing=0.25, steps=1, spacing_override=bad)
    with pytest.raises(ConfigError, match="spacing-override"):
        load_world_model("copy-last", spacing_override=bad)  # not ignored where it cannot apply either


def test_spacing_override_zero_on_the_command_line_exits_2(tmp_path, monkeypatch, capsys):
    from drnwm.data.testing import make_tiny_dataset

    make_tiny_dataset(tmp_path / "ds", n_traj=1, length=12, size=(16, 16), splits={"test": ["traj_0"]})
    code, err = _main(monkeypatch, capsys, "rollout", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "o"),
                      "--checkpoint", "copy-last", "--spacing-override", "0", "--horizon", "4")
    assert code == 2 and "--spacing-override" in err, err
    assert not (tmp_path / "o").exists()
