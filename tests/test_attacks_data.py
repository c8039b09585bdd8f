"""Attacks on the data surfaces: RECON / rosbag import (names, ownership of trajectory folders,
camera.json, yaw shape), latent shards, `world generate --out` and `--spacing-override`.
Each test is written as an attack: it states what must not happen to the user's data."""

from __future__ import annotations

import json
import math
import os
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


# ----------------------------------------------------------------------------- S6: FIFOs in the dataset folder

def _cli(*args: str, timeout: float = 120) -> tuple[int, str]:
    """`drnwm ARGS` in a child process (a hang is a failure, not a stuck test run): (rc, stderr)."""
    import subprocess

    try:
        p = subprocess.run([sys.executable, "-c", "from drnwm.cli import main; main()", *args],
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"drnwm {' '.join(args)} hung (> {timeout} s)")
    return p.returncode, p.stderr


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_import_never_blocks_on_a_fifo_in_the_output_folder(tmp_path):
    raw = tmp_path / "raw" / "good.h5"
    _write_recon(raw, 9, 0)
    out = tmp_path / "o"
    out.mkdir()
    os.mkfifo(out / "camera.json")  # the hostile pass: `mkfifo o/camera.json; drnwm data import recon ...`
    code, err = _cli("data", "import", "recon", str(raw), str(out), "--size", "32x24")
    assert code == 2 and err.startswith("error:") and "camera.json" in err and "regular file" in err, err
    assert len(err.strip().splitlines()) == 1 and not (out / "good").exists()
    (out / "camera.json").unlink()
    code, err = _cli("data", "import", "recon", str(raw), str(out), "--size", "32x24")
    assert code == 0, err
    source = out / "good" / ".drnwm-source.json"
    source.unlink()
    os.mkfifo(source)  # a FIFO in place of a trajectory's provenance, then a re-run
    code, err = _cli("data", "import", "recon", str(raw), str(out), "--size", "32x24")
    assert code == 2 and ".drnwm-source.json" in err and "regular file" in err, err
    assert len(err.strip().splitlines()) == 1
    source.unlink()
    source.write_text("{}")
    (manifest,) = (out / ".ingest").glob("*.json")
    manifest.unlink()
    os.mkfifo(manifest)  # and in place of an input's manifest
    code, err = _cli("data", "import", "recon", str(raw), str(out), "--size", "32x24")
    assert code == 2 and manifest.name in err and "regular file" in err, err


def test_read_regular_refuses_what_is_not_a_regular_file(tmp_path):
    from drnwm.data.ingest.common import read_regular_text

    (tmp_path / "d").mkdir()
    with pytest.raises(DataError, match="folder"):
        read_regular_text(tmp_path / "d")
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "f")
        with pytest.raises(DataError, match="FIFO"):
            read_regular_text(tmp_path / "f")
    (tmp_path / "ok.json").write_text('{"a": 1}')
    assert read_regular_text(tmp_path / "ok.json") == '{"a": 1}'
    assert read_regular_text(tmp_path / "missing.json") is None
    (tmp_path / "bad.json").write_bytes(b"\xff\xfe")  # corrupt, but a file: unreadable, not refused
    with pytest.raises(ValueError):
        read_regular_text(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- S7: rosbag record-time jumps

def _write_jump_bag(path: Path, jump_ns: int, jump_at: int = 30, n: int = 60) -> None:
    """/tmp/hostile/mk_bag.py: odometry and a JPEG at 10 Hz for 6 s; from message `jump_at` on,
    record time jumps by `jump_ns` (a bag that was paused, or sim time mixed with wall time)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Odom, CI = T["nav_msgs/msg/Odometry"], T["sensor_msgs/msg/CompressedImage"]
    P, Q, Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    V, Tw = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Twist"]
    PwC, TwC = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"]

    def hdr(t: int):
        return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                        frame_id="odom")

    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as w:
        co = w.add_connection("/odom", Odom.__msgtype__, typestore=ts)
        ci = w.add_connection("/image_raw/compressed", CI.__msgtype__, typestore=ts)
        for k in range(n):
            t = 10**9 + k * 10**8 + (jump_ns if k >= jump_at else 0)
            odom = Odom(header=hdr(t), child_frame_id="base",
                        pose=PwC(pose=Pose(position=P(x=0.1 * k, y=0.0, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)),
                                 covariance=np.zeros(36)),
                        twist=TwC(twist=Tw(linear=V(x=0.0, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)),
                                  covariance=np.zeros(36)))
            w.write(co, t, ts.serialize_ros1(odom, Odom.__msgtype__))
            img = CI(header=hdr(t), format="jpeg", data=np.frombuffer(_jpeg((k * 10) % 250), np.uint8))
            w.write(ci, t + 1000, ts.serialize_ros1(img, CI.__msgtype__))


def _bag_options(max_gap: float = 1.0) -> dict:
    return {"odom_topics": ["/odom"], "image_topics": ["/image_raw/compressed"], "yaw_offset": 0.0,
            "image": {"width": SIZE[0], "height": SIZE[1], "crop": True}, "min_frames": 8, "rate": 4.0,
            "max_gap": max_gap, "forward_eps": 1e-5}


def test_rosbag_time_jump_cuts_the_trajectory_without_generating_ticks_across_it(tmp_path):
    import time

    from drnwm.data.ingest.rosbag import import_rosbags, read_bag

    jumps = {"day": 86_400 * 10**9, "11.6 days": 10**15, "sim->wall": 1_700_000_000 * 10**9}
    for label, jump in jumps.items():
        bag = tmp_path / label.replace(" ", "_").replace(">", "") / "d" / "x.bag"
        _write_jump_bag(bag, jump)
        start = time.monotonic()
        images, position, yaw, valid, warnings = read_bag(bag, _bag_options())
        # 6 s of data at 4 Hz: 24 ticks, plus one marking the gap; before: one tick per 0.25 s of the jump
        assert len(images) <= 30, (label, len(images))
        assert time.monotonic() - start < 20
        assert any("max-gap" in w for w in warnings), warnings
        summary = import_rosbags([bag.parent.parent], tmp_path / f"out_{bag.parent.parent.name}", "scand",
                                 size=SIZE, progress=False)
        names = summary["per_input"][0]["trajectories"]
        assert names == ["d_x_0", "d_x_1"], (label, summary)  # both sides of the jump, cut there
        first = _position(tmp_path / f"out_{bag.parent.parent.name}", "d_x_0")
        second = _position(tmp_path / f"out_{bag.parent.parent.name}", "d_x_1")
        assert first[:, 0].max() < 3.0 <= second[:, 0].min()  # nothing from one side leaks into the other


# ----------------------------------------------------------------------------- S8: RECON fill-value bomb

def _write_recon_bomb(path: Path, rows: int, n: int = 10, chunk_rows: int = 1024, write_chunk: bool = False) -> None:
    """/tmp/hostile/mk_recon.py: `jackal/position` claims `rows` rows that are only a fill value
    (a few KB on disk); yaw and images hold `n` frames."""
    with h5py.File(path, "w") as f:
        g = f.create_group("jackal")
        d = g.create_dataset("position", shape=(rows, 3), dtype="f8", chunks=(chunk_rows, 3), compression="gzip",
                             fillvalue=0.0)
        if write_chunk:  # one written chunk: compresses to almost nothing, decompresses to chunk_rows x 3 x 8 B
            d[:chunk_rows] = 0.0
            d[:n] = np.stack([np.arange(n) * 0.25, np.zeros(n), np.zeros(n)], 1)
        g.create_dataset("yaw", data=np.zeros(n))
        ds = f.create_dataset("images/rgb_left", (n,), dtype=h5py.vlen_dtype(np.dtype("uint8")))
        for i in range(n):
            ds[i] = np.frombuffer(_jpeg(20 * i + 10), np.uint8)


def _peak_alloc(fn) -> tuple[object, int]:
    import tracemalloc

    tracemalloc.start()
    try:
        try:
            result = fn()
        except Exception as e:  # noqa: BLE001 - the caller looks at what it was
            result = e
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_recon_position_claiming_millions_of_fill_rows_is_not_read_whole(tmp_path):
    from drnwm.data.ingest.common import InputSkipped
    from drnwm.data.ingest.recon import recon_worker

    options = {"image": {"width": SIZE[0], "height": SIZE[1], "crop": True}, "min_frames": 8}
    bomb = tmp_path / "bomb.h5"
    _write_recon_bomb(bomb, 3_000_000)  # 72 MB of float64 from a file of a few KB
    assert bomb.stat().st_size < 100_000
    result, peak = _peak_alloc(lambda: recon_worker(bomb, "bomb", options))
    assert peak < 16 * 2**20, peak  # only the 10 rows the images need are read
    trajs, warnings = result
    assert trajs[0].num_frames == 10 and any("lengths differ" in w for w in warnings)
    # a chunk that decompresses to far more than a trajectory's poses is refused before reading
    chunky = tmp_path / "chunky.h5"
    _write_recon_bomb(chunky, 3_000_000, chunk_rows=3_000_000, write_chunk=True)  # 72 MB chunk
    result, peak = _peak_alloc(lambda: recon_worker(chunky, "chunky", options))
    assert isinstance(result, InputSkipped) and "chunk" in str(result), result
    assert peak < 16 * 2**20, peak
    # every dataset claiming more frames than any recording has: refused by shape, nothing read
    huge = tmp_path / "huge.h5"
    with h5py.File(huge, "w") as f:
        for name, shape in (("jackal/position", (50_000_000, 3)), ("jackal/yaw", (50_000_000,))):
            f.create_dataset(name, shape=shape, dtype="f8", chunks=(4096,) + shape[1:], fillvalue=0.0)
        f.create_dataset("images/rgb_left", (50_000_000,), dtype=h5py.vlen_dtype(np.dtype("uint8")), chunks=(4096,))
    result, peak = _peak_alloc(lambda: recon_worker(huge, "huge", options))
    assert isinstance(result, InputSkipped) and "50000000" in str(result), result
    assert peak < 16 * 2**20, peak


def test_recon_datasets_of_the_wrong_kind_are_skipped_with_the_reason(tmp_path):
    from drnwm.data.ingest.common import InputSkipped
    from drnwm.data.ingest.recon import recon_worker

    options = {"image": {"width": SIZE[0], "height": SIZE[1], "crop": True}, "min_frames": 8}
    path = tmp_path / "strings.h5"
    _write_recon(path, 9, 0)
    with h5py.File(path, "a") as f:
        del f["jackal/position"]
        f["jackal/position"] = np.array([["a", "b", "c"]] * 9, dtype="S1")
    with pytest.raises(InputSkipped, match="jackal/position"):
        recon_worker(path, "strings", options)
    with h5py.File(path, "a") as f:
        del f["jackal/position"]
        f.create_group("jackal/position")
    with pytest.raises(InputSkipped, match="jackal/position"):
        recon_worker(path, "strings", options)


# ----------------------------------------------------------------------------- M2: names that are not split-file lines

@pytest.mark.parametrize("stem", ["x\ny", "tail ", " lead", "tab\tbed", "cr\rx", "ls\u2028x"])
def test_import_refuses_names_that_cannot_be_a_line_of_a_split_file(tmp_path, stem):
    from drnwm.data.ingest.split import make_split

    raw = tmp_path / "raw"
    _write_recon(raw / f"{stem}.h5", 9, 0)
    _write_recon(raw / "ok_0.h5", 9, 1)
    _write_recon(raw / "ok_1.h5", 9, 2)
    out = tmp_path / "ds"
    summary = _import(raw, out)
    reason = _skipped(summary)[f"{stem}.h5"]
    assert "split file" in reason, reason
    assert not (out / stem).exists()
    assert summary["trajectories"] == 2
    from drnwm.data.ingest.common import format_summary

    text = format_summary(summary)  # one line per skipped input, the name escaped
    assert len(text.splitlines()) == 1 + len(summary["skipped"]) + len(summary["warnings"]), text
    splits = make_split(out, 0.5, 0)
    from drnwm.data.layout import read_traj_names, split_file

    assert sorted(n for s in ("train", "val", "test") for n in read_traj_names(split_file(out, s))) == ["ok_0", "ok_1"]
    assert sorted(sum(splits.values(), [])) == ["ok_0", "ok_1"]


def test_split_refuses_a_dataset_holding_a_name_that_is_not_a_split_line(tmp_path):
    from drnwm.data.ingest.split import make_split
    from drnwm.data.testing import make_tiny_dataset

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=2, length=6, size=(16, 16))
    shutil.copytree(root / "traj_0", root / "bad\nname")  # written by hand, not by the importer
    with pytest.raises(DataError, match="split file"):
        make_split(root, 0.5, 0)


# ----------------------------------------------------------------------------- M5: symlinked splits/

@pytest.mark.parametrize("where", ["splits", "splits/train"])
def test_split_does_not_write_through_a_symlink_into_another_dataset(tmp_path, monkeypatch, capsys, where):
    from drnwm.data.ingest.split import make_split
    from drnwm.data.testing import make_tiny_dataset

    other, root = tmp_path / "other", tmp_path / "ds"
    make_tiny_dataset(other, n_traj=3, length=6, size=(16, 16))
    make_split(other, 0.34, 0)
    before = {p.relative_to(other): p.read_bytes() for p in (other / "splits").rglob("*") if p.is_file()}
    make_tiny_dataset(root, n_traj=3, length=6, size=(16, 16), splits=None)
    shutil.rmtree(root / "splits", ignore_errors=True)
    if where == "splits":
        (root / "splits").symlink_to(other / "splits")
    else:
        (root / "splits").mkdir()
        (root / "splits" / "train").symlink_to(other / "splits" / "train")
    code, err = _main(monkeypatch, capsys, "data", "split", str(root))
    assert code == 2 and err.startswith("error:") and "symlink" in err, err
    assert len(err.strip().splitlines()) == 1
    after = {p.relative_to(other): p.read_bytes() for p in (other / "splits").rglob("*") if p.is_file()}
    assert after == before


# ----------------------------------------------------------------------------- M6: --spacing / --max-gap

@pytest.mark.parametrize("flag,value", [("--spacing", "-1"), ("--spacing", "nan"), ("--spacing", "0"),
                                        ("--spacing", "inf"), ("--max-gap", "0"), ("--max-gap", "-1"),
                                        ("--max-gap", "nan"), ("--max-gap", "inf"), ("--max-gap", "1e9"), ("--yaw-offset", "nan")])
def test_rosbag_spacing_and_max_gap_must_be_positive_finite(tmp_path, monkeypatch, capsys, flag, value):
    from test_ingest import _write_bag

    _write_bag(tmp_path / "b" / "d" / "x.bag", "/odom", "/image_raw/compressed", "compressed", duration=3.0)
    out = tmp_path / "out"
    code, err = _main(monkeypatch, capsys, "data", "import", "rosbag", str(tmp_path / "b"), str(out), "-d", "custom",
                      "--odom-topic", "/odom", "--image-topic", "/image_raw/compressed", "--spacing", "0.3",
                      "--size", "32x24", flag, value)
    assert code == 2 and err.startswith("error:") and flag in err, err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
