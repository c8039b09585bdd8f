"""Train/val/test split of an imported dataset: DIR/splits/{train,val,test}/traj_names.txt."""

from __future__ import annotations

import os
from pathlib import Path

from drnwm.data.layout import list_trajectories, write_traj_names
from drnwm.data.partition import DEFAULT_VAL_FRACTION, SPLITS, partition, seeded_order
from drnwm.errors import DataError


def make_split(root: str | os.PathLike, test_fraction: float = 0.2, seed: int = 0,
               val_fraction: float = DEFAULT_VAL_FRACTION) -> dict[str, list[str]]:
    """Shuffle the trajectories with `seed`, put round(F * N) in test and round(V * N) of the rest
    in val (at least one each when the fraction > 0 and N allows, never all), write the three lists
    (sorted) atomically. The test list does not depend on `val_fraction`. Returns {split: names}."""
    names = list_trajectories(root)
    if not names:
        raise DataError(f"{root}: no trajectories (folders with traj_data.pkl) to split")
    splits = partition(names, seeded_order(len(names), seed), test_fraction, val_fraction)
    for split in SPLITS:
        write_traj_names(root, split, splits[split])
    return splits
