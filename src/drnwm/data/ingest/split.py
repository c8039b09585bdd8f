"""Train/val/test split of an imported dataset: DIR/splits/{train,val,test}/traj_names.txt."""

from __future__ import annotations

import os
from pathlib import Path

from drnwm.data.layout import SPLITS_DIR, list_trajectories, write_traj_names
from drnwm.data.partition import DEFAULT_VAL_FRACTION, SPLITS, partition, seeded_order
from drnwm.errors import DataError


def split_line_problem(name: str, source: str = "") -> str | None:
    """Why `name` cannot be one line of a split file (`traj_names.txt`, read back with
    `str.splitlines` and stripped), or None: a control or format character or a line / paragraph
    separator anywhere (`isprintable`; the plain space is the only whitespace allowed), or
    whitespace at either end."""
    if name != name.strip() or not name.isprintable():
        return (f"trajectory name {name!r}{source} has a control character, a line separator or leading / "
                "trailing whitespace, so it cannot be one line of a split file (splits/<split>/traj_names.txt)")
    return None


def _check_split_folders(root: Path) -> None:
    """DataError when DIR/splits or DIR/splits/<split> is a symlink (the lists would be written
    into whatever it points at, e.g. another dataset's splits) or exists and is not a folder."""
    for rel in (SPLITS_DIR, *(f"{SPLITS_DIR}/{s}" for s in SPLITS)):
        path = root / rel
        if path.is_symlink():
            raise DataError(f"{path} is a symlink (to {os.readlink(path)}); the split lists would be written where "
                            "it points, so nothing was written: replace it with a folder")
        if path.exists() and not path.is_dir():
            raise DataError(f"{path} exists and is not a folder; nothing was written")


def make_split(root: str | os.PathLike, test_fraction: float = 0.2, seed: int = 0,
               val_fraction: float = DEFAULT_VAL_FRACTION) -> dict[str, list[str]]:
    """Shuffle the trajectories with `seed`, put round(F * N) in test and round(V * N) of the rest
    in val (at least one each when the fraction > 0 and N allows, never all), write the three lists
    (sorted) atomically. The test list does not depend on `val_fraction`. Returns {split: names}.

    Refused (DataError, nothing written): a symlinked `splits/` or `splits/<split>` folder, and a
    trajectory folder whose name cannot be one line of a split file (newline, control character,
    leading / trailing whitespace: `drnwm data import` never writes one)."""
    root = Path(root)
    names = list_trajectories(root)
    if not names:
        raise DataError(f"{root}: no trajectories (folders with traj_data.pkl) to split")
    bad = [n for n in names if split_line_problem(n)]
    if bad:
        raise DataError(f"{root}: trajectory folder name(s) {', '.join(repr(n) for n in bad[:5])} cannot be one line "
                        "of a split file (control character, line separator or leading / trailing whitespace); "
                        "rename the folder(s)")
    _check_split_folders(root)
    splits = partition(names, seeded_order(len(names), seed), test_fraction, val_fraction)
    for split in SPLITS:
        write_traj_names(root, split, splits[split])
    return splits
