"""Train/test split of an imported dataset: DIR/splits/{train,test}/traj_names.txt."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from drnwm.errors import ConfigError, DataError
from drnwm.utils.io import atomic_write_text


def list_trajectories(root: str | os.PathLike) -> list[str]:
    """Sorted names of DIR's sub-folders holding a traj_data.pkl (hidden and temp folders excluded)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    return sorted(
        p.name for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and p.name != "splits" and (p / "traj_data.pkl").is_file()
    )


def make_split(root: str | os.PathLike, test_fraction: float = 0.2, seed: int = 0) -> tuple[list[str], list[str]]:
    """Shuffle the trajectories with `seed`, put round(F * N) in test (at least one when F > 0 and
    N > 1, never all), write both lists (sorted) atomically. Returns (train, test)."""
    if not 0.0 <= test_fraction < 1.0:
        raise ConfigError(f"--test-fraction must be in [0, 1), got {test_fraction}")
    names = list_trajectories(root)
    if not names:
        raise DataError(f"{root}: no trajectories (folders with traj_data.pkl) to split")
    order = np.random.default_rng(seed).permutation(len(names))
    n_test = int(round(test_fraction * len(names)))
    if test_fraction > 0 and len(names) > 1:
        n_test = min(max(n_test, 1), len(names) - 1)
    test = sorted(names[i] for i in order[:n_test])
    train = sorted(names[i] for i in order[n_test:])
    for split, items in (("train", train), ("test", test)):
        atomic_write_text(Path(root) / "splits" / split / "traj_names.txt", "".join(f"{n}\n" for n in items))
    return train, test
