"""Restricted unpickler and NWM actions."""

from __future__ import annotations

import math
import os
import pickle

import numpy as np
import pytest
import torch

from drnwm.data import safe_pickle
from drnwm.data.actions import REL_T_SCALE, from_nwm_action, nwm_action
from drnwm.data.layout import load_index
from drnwm.errors import DataError, UnsafePickleError


class _Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


class _EvilOpen:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


@pytest.mark.parametrize("evil_cls", [_Evil, _EvilOpen])
def test_malicious_pickle_is_refused_and_does_not_run(tmp_path, evil_cls):
    target = tmp_path / "pwned"
    path = tmp_path / "traj_data.pkl"
    path.write_bytes(pickle.dumps({"position": [evil_cls(str(target))]}))
    with pytest.raises(UnsafePickleError) as e:
        safe_pickle.load(path)
    msg = str(e.value)
    assert str(path) in msg
    assert ("system" in msg) or ("open" in msg)
    assert not target.exists()
    # the bytes entry point refuses too
    with pytest.raises(UnsafePickleError):
        safe_pickle.loads(path.read_bytes())
    assert not target.exists()


def test_other_globals_refused():
    for obj in [torch.nn.Linear, np.load, math.sqrt]:
        with pytest.raises(UnsafePickleError):
            safe_pickle.loads(pickle.dumps(obj))


def test_plain_data_and_numpy_load(tmp_path):
    data = {
        "position": np.random.default_rng(0).normal(size=(7, 2)),
        "yaw": np.linspace(-3, 3, 7),
        "meta": [1, 2.5, "x", (3, None), {4, 5}, frozenset({6}), b"raw", complex(1, 2), np.float64(2.0), np.int64(3)],
        "f32": np.arange(6, dtype=np.float32).reshape(2, 3),
    }
    for proto in (2, 4, 5):
        out = safe_pickle.load(pickle.dumps(data, protocol=proto))
        np.testing.assert_array_equal(out["position"], data["position"])
        np.testing.assert_array_equal(out["f32"], data["f32"])
        assert out["position"].dtype == np.float64 and out["meta"] == data["meta"]


def test_corrupt_pickle_is_data_error(tmp_path):
    p = tmp_path / "x.pkl"
    p.write_bytes(pickle.dumps({"a": np.zeros(100)})[:40])
    with pytest.raises(DataError, match="x.pkl"):
        safe_pickle.load(p)
    with pytest.raises(DataError, match="cannot read"):
        safe_pickle.load(tmp_path / "missing.pkl")


def test_nwm_shipped_index_files_load(shared_dir):
    files = sorted((shared_dir / "nwm_data_splits").glob("*/test/*.pkl"))
    if not files:
        pytest.skip("no NWM index files in ../shared")
    for f in files:
        rows = load_index(f)
        assert rows and all(isinstance(r[0], str) and len(r) == 4 for r in rows), f
        assert all(r[2] <= r[3] for r in rows), f


def _matrix(p):
    x, y, yaw = p.tolist()
    return np.array([[math.cos(yaw), -math.sin(yaw), x], [math.sin(yaw), math.cos(yaw), y], [0, 0, 1]])


def test_actions_match_explicit_se2_matrices():
    from drnwm.geometry.se2 import relative_pose

    rng = np.random.default_rng(1)
    spacing = 0.38
    ref = torch.from_numpy(np.c_[rng.uniform(-20, 20, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
    tgt = torch.from_numpy(np.c_[rng.uniform(-20, 20, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
    got = nwm_action(relative_pose(ref, tgt), spacing)
    lo, hi = np.array([-2.5, -4.0]), np.array([5.0, 4.0])
    for r, t, a in zip(ref, tgt, got):
        rel = np.linalg.inv(_matrix(r)) @ _matrix(t)
        xy = rel[:2, 2] / spacing
        want_xy = 2 * (xy - lo) / (hi - lo) - 1
        want_yaw = math.atan2(rel[1, 0], rel[0, 0])
        np.testing.assert_allclose(a[:2].numpy(), want_xy, atol=1e-9)
        d = (a[2].item() - want_yaw + math.pi) % (2 * math.pi) - math.pi
        assert abs(d) < 1e-9
        assert -math.pi <= a[2].item() < math.pi


def test_action_round_trip_and_constants():
    rel = torch.tensor([[1.0, -0.5, 3.0], [0.0, 0.0, 0.0], [-0.3, 2.0, -3.1]], dtype=torch.float64)
    back = from_nwm_action(nwm_action(rel, 0.25), 0.25)
    torch.testing.assert_close(back, rel)
    # zero motion maps to the normalised point of (0, 0): (-1/3, 0)
    torch.testing.assert_close(nwm_action(torch.zeros(3, dtype=torch.float64), 0.25),
                               torch.tensor([-1 / 3, 0.0, 0.0], dtype=torch.float64))
    assert REL_T_SCALE == 128
