"""`drnwm data check` names each corruption kind; exit codes 0 / 1; no tracebacks."""

from __future__ import annotations

import os
import pickle

import numpy as np
from typer.testing import CliRunner

from drnwm.cli import build_app
from drnwm.data.check import check_dataset
from drnwm.data.testing import make_tiny_dataset


class _Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def _dump(path, obj):
    with open(path, "wb") as f:
        pickle.dump(obj, f)


def test_clean_dataset_passes(tmp_path):
    make_tiny_dataset(tmp_path / "ok", n_traj=2, length=10, splits={"train": ["traj_0", "traj_1"]})
    assert check_dataset(tmp_path / "ok", context=4, horizon=4) == []
    r = CliRunner().invoke(build_app(), ["data", "check", str(tmp_path / "ok"), "--context", "4", "--horizon", "4"])
    assert r.exit_code == 0, r.output
    assert "no problems" in r.output


def test_every_corruption_kind_is_named(tmp_path):
    root = tmp_path / "bad"
    n = 10
    names = make_tiny_dataset(root, n_traj=9, length=[n] * 8 + [5], splits={"test": ["traj_0", "ghost_traj"]})
    (root / "traj_0" / "3.jpg").unlink()  # missing frame
    (root / "traj_1" / "2.jpg").write_bytes(b"\xff\xd8garbage")  # undecodable frame
    data = (root / "traj_2" / "6.jpg").read_bytes()
    (root / "traj_2" / "6.jpg").write_bytes(data[: len(data) // 2])  # truncated JPEG
    (root / "traj_3" / "traj_data.pkl").unlink()  # missing traj_data.pkl
    target = tmp_path / "pwned"
    _dump(root / "traj_4" / "traj_data.pkl", {"position": _Evil(target), "yaw": np.zeros(n)})  # unsafe
    pos = np.zeros((n, 2))
    pos[7, 1] = np.inf
    _dump(root / "traj_5" / "traj_data.pkl", {"position": pos, "yaw": np.zeros(n)})  # non-finite
    _dump(root / "traj_6" / "traj_data.pkl", {"position": np.zeros((n, 3)), "yaw": np.zeros(n)})  # shape
    _dump(root / "traj_7" / "traj_data.pkl", {"position": np.zeros((n + 2, 2)), "yaw": np.zeros(n + 2)})  # length
    # traj_8 has 5 frames: too short for context 4 + horizon 4
    (root / "traj_9").mkdir()
    (root / "traj_9" / "traj_data.pkl").write_bytes(b"\x80\x04not a pickle")  # malformed pickle
    (root / "traj_9" / "0.jpg").write_bytes((root / "traj_8" / "0.jpg").read_bytes())

    problems = check_dataset(root, context=4, horizon=4)
    found = {(p.kind, p.traj, p.frame) for p in problems}
    expected = {
        ("missing_frame", "traj_0", 3), ("undecodable_frame", "traj_1", 2), ("undecodable_frame", "traj_2", 6),
        ("missing_pose_file", "traj_3", None), ("unsafe_pickle", "traj_4", None), ("nonfinite_pose", "traj_5", 7),
        ("bad_pose_shape", "traj_6", None), ("length_mismatch", "traj_7", None), ("too_short", "traj_8", None),
        ("malformed_pose_file", "traj_9", None), ("missing_split_traj", "ghost_traj", None),
    }
    assert expected <= found, expected - found
    assert ("missing_frame", "traj_7", 10) in found  # the poses reach frames that do not exist
    assert not target.exists()
    assert len(names) == 9

    r = CliRunner().invoke(build_app(), ["data", "check", str(root), "--context", "4", "--horizon", "4"])
    assert r.exit_code == 1
    assert r.exception is None or isinstance(r.exception, SystemExit)
    for kind, traj, _ in expected:
        assert kind in r.output and traj in r.output
    assert "Traceback" not in r.output


def test_check_missing_dir_is_clean_error(tmp_path):
    r = CliRunner().invoke(build_app(), ["data", "check", str(tmp_path / "nope")])
    assert r.exit_code == 1 and "empty_dataset" in r.output
