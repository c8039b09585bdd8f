"""Train/test split of an imported dataset: DIR/splits/{train,test}/traj_names.txt."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from drnwm.data.layout import list_trajectories, write_traj_names
from drnwm.errors import ConfigError, DataError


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
        write_traj_names(root, split, items)
    return train, test
