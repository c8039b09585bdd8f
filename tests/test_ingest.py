"""Ingestion of raw RECON HDF5 files and ROS1 bags (written here with h5py / rosbags)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from drnwm.data import safe_pickle
from drnwm.data.ingest.common import SUMMARY_FILE
from drnwm.data.ingest.recon import import_recon
from drnwm.data.ingest.rosbag import import_rosbags, quat_to_yaw

SIZE = (32, 24)
HEADING = 0.7  # world heading of the simulated robot (rad)


def _jpeg(value: int, w: int = 64, h: int = 48, channels: int = 3) -> bytes:
    img = np.full((h, w, channels), value, np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _gray_of(path: Path) -> float:
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (SIZE[1], SIZE[0], 3)
    return float(img.mean())


def _check_clean(root: Path, horizon: int = 4) -> None:
    from drnwm.data.check import check_dataset

    problems = check_dataset(root, context=4, horizon=horizon)
    assert problems == [], problems


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- RECON

def _write_recon(path: Path, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.uniform(0, 0.3, (n, 3)), axis=0)
    yaw = rng.uniform(-3, 3, n)
    with h5py.File(path, "w") as f:
        f["jackal/position"] = pos
        f["jackal/yaw"] = yaw
        dt = h5py.vlen_dtype(np.dtype("uint8"))
        ds = f.create_dataset("images/rgb_left", (n,), dtype=dt)
        for i in range(n):
            ds[i] = np.frombuffer(_jpeg(20 * i + 10), np.uint8)
    return pos, yaw


def test_recon_import_and_truncated_file(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    expected = {f"jackal_{i}": _write_recon(raw / f"jackal_{i}.hdf5", 9, i) for i in range(2)}
    good = (raw / "jackal_0.hdf5").read_bytes()
    (raw / "broken.hdf5").write_bytes(good[: len(good) // 2])
    out = tmp_path / "recon"
    summary = import_recon([raw], out, SIZE, progress=False)

    assert summary["trajectories"] == 2 and summary["frames"] == 18
    assert len(summary["skipped"]) == 1 and "broken.hdf5" in summary["skipped"][0]["input"]
    assert summary["skipped"][0]["reason"]
    for name, (pos, yaw) in expected.items():
        data = safe_pickle.load(out / name / "traj_data.pkl")
        assert data["position"].dtype == np.float64 and data["position"].shape == (9, 2)
        np.testing.assert_allclose(data["position"], pos[:, :2])
        np.testing.assert_allclose(data["yaw"], yaw)
        for i in range(9):
            assert abs(_gray_of(out / name / f"{i}.jpg") - (20 * i + 10)) < 3
    assert json.loads((out / SUMMARY_FILE).read_text())["trajectories"] == 2
    _check_clean(out)


# ----------------------------------------------------------------------------- ROS bags

def _x_of(t: float) -> float:
    """Distance along the heading: forward 1 m/s for 3 s, backward for 1 s, forward for 2 s."""
    if t <= 3:
        return t
    if t <= 4:
        return 3 - (t - 3)
    return 2 + (t - 4)


def _write_bag(path: Path, odom_topic: str | None, image_topic: str, image_kind: str, yaw_offset: float = 0.0,
               duration: float = 6.0, bad_image_at: int | None = None) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    P, Q, Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    V, Tw = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Twist"]
    PwC, TwC = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"]

    def header(ns: int) -> object:
        return Header(seq=0, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base")

    msgs = []  # (ns, topic, msgtype, message)
    odom_yaw = HEADING - yaw_offset  # what the odometry reports; the preset's offset undoes it
    for k in range(int(duration * 20) + 1):  # odometry at 20 Hz, aligned with the 4 Hz ticks
        ns = k * 50_000_000
        d = _x_of(ns / 1e9)
        pose = Pose(position=P(x=1.0 + d * math.cos(HEADING), y=-2.0 + d * math.sin(HEADING), z=0.0),
                    orientation=Q(x=0.0, y=0.0, z=math.sin(odom_yaw / 2), w=math.cos(odom_yaw / 2)))
        msg = T["nav_msgs/msg/Odometry"](
            header=header(ns), child_frame_id="base", pose=PwC(pose=pose, covariance=np.zeros(36)),
            twist=TwC(twist=Tw(linear=V(x=0.0, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)), covariance=np.zeros(36)))
        if odom_topic:
            msgs.append((ns, odom_topic, "nav_msgs/msg/Odometry", msg))
    for i in range(int(duration * 10) + 1):  # images at 10 Hz; gray level encodes the index
        ns, value = i * 100_000_000, 40 + 3 * i
        if image_kind == "compressed":
            data = np.frombuffer(_jpeg(value), np.uint8)
            if i == bad_image_at:
                data = np.frombuffer(b"not a jpeg at all", np.uint8)
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(ns), format="jpeg", data=data)
            msgs.append((ns, image_topic, "sensor_msgs/msg/CompressedImage", msg))
        else:
            channels = 1 if image_kind == "mono8" else 3
            img = np.full((48, 64, channels), value, np.uint8).reshape(-1)
            msg = T["sensor_msgs/msg/Image"](header=header(ns), height=48, width=64, encoding=image_kind,
                                             is_bigendian=0, step=64 * channels, data=img)
            msgs.append((ns, image_topic, "sensor_msgs/msg/Image", msg))
    msgs.sort(key=lambda m: m[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as writer:
        conns = {}
        for _, topic, msgtype, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for ns, topic, msgtype, msg in msgs:
            writer.write(conns[topic], ns + 10**9, ts.serialize_ros1(msg, msgtype))


def _expected_frames(start_tick: int, n: int):
    """(position (n, 2), image gray levels (n,)) at ticks start_tick.. of the simulated bag."""
    t = (start_tick + np.arange(n)) * 0.25
    d = np.array([_x_of(v) for v in t])
    pos = np.stack([1.0 + d * math.cos(HEADING), -2.0 + d * math.sin(HEADING)], -1)
    gray = 40 + 3 * np.floor(t * 10 + 1e-9)
    return pos, gray


CASES = [
    ("scand", "/jackal_velocity_controller/odom", "/camera/rgb/image_raw/compressed", "compressed", 0.0),
    ("scand", "/odom", "/image_raw/compressed", "compressed", 0.0),
    ("tartan_drive", "/odometry/filtered_odom", "/multisense/left/image_rect_color", "rgb8", math.pi / 2),
    ("sacson", "/odometry", "/fisheye_image/compressed", "compressed", 0.0),
]


@pytest.mark.parametrize("dataset,odom,image,kind,offset", CASES)
def test_rosbag_presets(tmp_path, dataset, odom, image, kind, offset):
    bag = tmp_path / "raw" / "run_a" / "bag1.bag"
    _write_bag(bag, odom, image, kind, yaw_offset=offset)
    out = tmp_path / dataset
    summary = import_rosbags([tmp_path / "raw"], out, dataset, size=SIZE, progress=False)
    # 25 ticks (0..6 s): forward 0..3 s = ticks 0..12, backward to 4 s, forward ticks 16..24
    names = sorted(p.name for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert names == ["run_a_bag1_0", "run_a_bag1_1"], summary
    for name, start, n in (("run_a_bag1_0", 0, 13), ("run_a_bag1_1", 16, 9)):
        data = safe_pickle.load(out / name / "traj_data.pkl")
        pos, gray = _expected_frames(start, n)
        np.testing.assert_allclose(data["position"], pos, atol=1e-9)
        np.testing.assert_allclose(data["yaw"], np.full(n, HEADING), atol=1e-9)  # quaternion + offset
        assert len(list((out / name).glob("*.jpg"))) == n
        for i in (0, n // 2, n - 1):
            assert abs(_gray_of(out / name / f"{i}.jpg") - gray[i]) < 2.5
    assert summary["frames"] == 22 and summary["seconds"] == (12 + 8) * 0.25
    assert json.loads((out / "camera.json").read_text())["dataset"] == dataset
    _check_clean(out)


@pytest.mark.parametrize("kind", ["bgr8", "mono8"])
def test_rosbag_custom_raw_images(tmp_path, kind):
    bag = tmp_path / "raw" / "c" / "x.bag"
    _write_bag(bag, "/my/odom", "/my/cam", kind, duration=3.0)
    out = tmp_path / "custom"
    summary = import_rosbags([bag], out, "custom", odom_topics=["/my/odom"], image_topics=["/my/cam"],
                             spacing=0.3, size=SIZE, progress=False)
    assert summary["trajectories"] == 1 and summary["frames"] == 13
    assert abs(_gray_of(out / "c_x_0" / "5.jpg") - (40 + 3 * 12)) < 2.5
    _check_clean(out)


def test_rosbag_quaternion_yaw():
    yaw = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    assert np.allclose(quat_to_yaw(0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)), yaw)


def test_rosbag_corrupted_inputs_reported(tmp_path):
    raw = tmp_path / "raw" / "d"
    _write_bag(raw / "good.bag", "/odometry", "/fisheye_image/compressed", "compressed", duration=3.0)
    _write_bag(raw / "noodom.bag", None, "/fisheye_image/compressed", "compressed", duration=3.0)
    _write_bag(raw / "badimg.bag", "/odometry", "/fisheye_image/compressed", "compressed", bad_image_at=25)
    good = (raw / "good.bag").read_bytes()
    (raw / "trunc.bag").write_bytes(good[: len(good) // 3])
    out = tmp_path / "sacson"
    summary = import_rosbags([raw], out, "sacson", size=SIZE, progress=False)
    skipped = {Path(s["input"]).name: s["reason"] for s in summary["skipped"]}
    assert set(skipped) == {"noodom.bag", "trunc.bag"}
    assert "no odometry topic" in skipped["noodom.bag"]
    warn = [w for w in summary["warnings"] if Path(w["input"]).name == "badimg.bag"]
    assert warn and "undecodable image" in warn[0]["warning"]
    # image 25 (t = 2.5 s) is the one taken at tick 10: the first piece ends at tick 9
    data = safe_pickle.load(out / "d_badimg_0" / "traj_data.pkl")
    assert len(data["position"]) == 10
    assert (out / "d_good_0" / "traj_data.pkl").is_file()
    _check_clean(out)


def _bags_for_resume(raw: Path) -> None:
    for i in range(3):
        _write_bag(raw / f"b{i}.bag", "/odometry", "/fisheye_image/compressed", "compressed", duration=3.0 + i)


def test_rosbag_resume_after_sigkill_is_byte_identical(tmp_path):
    raw = tmp_path / "raw" / "r"
    _bags_for_resume(raw)
    ref, out = tmp_path / "ref", tmp_path / "out"
    import_rosbags([raw], ref, "sacson", size=SIZE, progress=False)

    # Kill the importing process with SIGKILL right after its second trajectory is renamed into place.
    script = f"""
import os, signal
import drnwm.data.ingest.common as c
real, calls = c.write_trajectory, []
def dying(out_dir, traj):
    real(out_dir, traj)
    calls.append(1)
    if len(calls) == 2:
        os.kill(os.getpid(), signal.SIGKILL)
c.write_trajectory = dying
from drnwm.data.ingest.rosbag import import_rosbags
import_rosbags([{str(raw)!r}], {str(out)!r}, "sacson", size={SIZE!r}, progress=False)
"""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    assert not (out / SUMMARY_FILE).exists()
    # a half-written trajectory from the crash must never look complete
    tmp = out / ".tmp-r_b2_0-crash"
    tmp.mkdir()
    (tmp / "0.jpg").write_bytes(b"partial")

    summary = import_rosbags([raw], out, "sacson", size=SIZE, progress=False)
    assert summary["reused_inputs"] >= 1
    assert _tree(out) == _tree(ref)


def test_rosbag_parallel_matches_serial(tmp_path):
    raw = tmp_path / "raw" / "p"
    _bags_for_resume(raw)
    a, b = tmp_path / "a", tmp_path / "b"
    import_rosbags([raw], a, "sacson", size=SIZE, progress=False)
    import_rosbags([raw], b, "sacson", size=SIZE, workers=2, progress=False)
    assert _tree(a) == _tree(b)


def test_cli_import_then_data_check(tmp_path):
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    raw = tmp_path / "raw"
    raw.mkdir()
    _write_recon(raw / "jackal_9.hdf5", 9, 9)
    _write_bag(tmp_path / "bags" / "s" / "one.bag", "/odom", "/image_raw/compressed", "compressed", duration=3.0)
    runner = CliRunner()
    res = runner.invoke(build_app(), ["data", "import", "recon", str(raw), str(tmp_path / "recon"), "--size", "32x24"])
    assert res.exit_code == 0 and "1 trajectories" in res.output, res.output
    res = runner.invoke(build_app(), ["data", "import", "rosbag", "--dataset", "scand", str(tmp_path / "bags"),
                                      str(tmp_path / "scand"), "--size", "32x24"])
    assert res.exit_code == 0 and "1 trajectories" in res.output, res.output
    for name in ("recon", "scand"):
        res = runner.invoke(build_app(), ["data", "check", str(tmp_path / name), "--horizon", "4"])
        assert res.exit_code == 0, res.output
