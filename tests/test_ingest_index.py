"""`drnwm data split` and `drnwm data make-index`: NWM-format test indices for new datasets."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from drnwm.data import safe_pickle
from drnwm.data.index import make_index, protocol_problems, write_index
from drnwm.data.ingest.split import make_split
from drnwm.data.layout import load_index, read_traj_names

LENGTHS = {"a": 70, "b": 140, "c": 20, "d": 300, "e": 68, "f": 90}


def _dataset(root: Path) -> Path:
    for name, n in LENGTHS.items():
        (root / name).mkdir(parents=True)
        pos = np.stack([np.arange(n) * 0.25, np.zeros(n)], -1)
        (root / name / "traj_data.pkl").write_bytes(pickle.dumps({"position": pos, "yaw": np.zeros(n)}))
    return root


def test_split_is_seeded_and_disjoint(tmp_path):
    root = _dataset(tmp_path / "ds")
    s = make_split(root, 0.34, seed=3, val_fraction=0.2)
    train, val, test = s["train"], s["val"], s["test"]
    assert sorted(train + val + test) == sorted(LENGTHS) and len(test) == 2 and len(val) == 1
    assert not set(train) & set(test) and not set(train) & set(val) and not set(val) & set(test)
    for split in ("train", "val", "test"):
        assert read_traj_names(root / "splits" / split / "traj_names.txt") == s[split]
    assert make_split(root, 0.34, seed=3, val_fraction=0.2) == s
    assert any(make_split(root, 0.34, seed=k)["test"] != test for k in range(4, 10))
    # the validation split is carved out of training: the test split stays what it was without it
    assert make_split(root, 0.34, seed=3, val_fraction=0.0)["test"] == test


@pytest.mark.parametrize("protocol,horizon", [("time", 64), ("rollout", 64), ("navigation", 8)])
def test_make_index_valid_and_nwm_format(tmp_path, protocol, horizon):
    root = _dataset(tmp_path / "ds")
    make_split(root, 0.0, seed=0, val_fraction=0.0)  # everything in train; index over all of it
    cases = make_index(root, protocol, n=20, seed=1, split="train")
    assert 0 < len(cases) <= 20 and len(set(cases)) == len(cases)
    assert protocol_problems(root, cases, protocol, split="train") == []
    for traj, t, lo, hi in cases:
        assert t % 8 == 3 and t + horizon <= LENGTHS[traj] - 1  # stride 8 from context_size - 1, as shipped
        assert (lo, hi) == ((8, 8) if protocol == "navigation" else (max(-64, -t), 64))
    path = tmp_path / f"{protocol}.pkl"
    write_index(path, cases)
    raw = safe_pickle.load(path)  # the same restricted reader as NWM's shipped files
    assert isinstance(raw, list) and all(type(c) is tuple and [type(v) for v in c] == [str, int, int, int] for c in raw)
    assert load_index(path) == cases
    assert make_index(root, protocol, n=20, seed=1, split="train") == cases
    assert "c" not in {c[0] for c in cases}  # 20 frames: too short for any protocol


def test_validate_index_rejects_bad_cases(tmp_path):
    root = _dataset(tmp_path / "ds")
    bad = [("a", 10, -10, 64), ("zz", 3, -3, 64), ("d", 1, -1, 64), ("b", 11, 8, 8)]
    problems = protocol_problems(root, bad, "time")
    assert len(problems) >= 4 and any("zz" in p for p in problems)
    assert protocol_problems(root, [("b", 11, 8, 8)], "navigation") == []


def test_shipped_nwm_indices_share_the_format(shared_dir):
    """Our generator's invariants hold for every case of NWM's own files."""
    files = sorted((shared_dir / "nwm_data_splits").glob("*/test/*.pkl"))
    assert files
    for f in files:
        for traj, t, lo, hi in load_index(f):
            assert t % 8 == 3
            assert (lo, hi) == ((8, 8) if f.name == "navigation_eval.pkl" else (max(-64, -t), 64))


def test_cli_split_and_make_index(tmp_path):
    from drnwm.cli import build_app

    root = _dataset(tmp_path / "ds")
    runner = CliRunner()
    res = runner.invoke(build_app(), ["data", "split", str(root), "--test-fraction", "0.5", "--seed", "0"])
    assert res.exit_code == 0, res.output
    for protocol, fname in (("time", "time.pkl"), ("navigation", "navigation_eval.pkl")):
        res = runner.invoke(build_app(), ["data", "make-index", str(root), "--protocol", protocol, "--n", "5"])
        assert res.exit_code == 0, res.output
        cases = load_index(root / "splits" / "test" / fname)
        assert cases and protocol_problems(root, cases, protocol, split="test") == []
