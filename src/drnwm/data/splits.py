"""Split files (`traj_names.txt`) and NWM's test index files (`time.pkl`, `rollout.pkl`, ...)."""

from __future__ import annotations

import numbers
import os
from pathlib import Path, PurePosixPath

from drnwm.data import safe_pickle
from drnwm.errors import DataError


def check_traj_name(name: str, source: str = "trajectory name") -> str:
    """`name` if it is a relative path inside the dataset root (no '..', not absolute, no NUL or
    backslash); DataError otherwise, so an index row or split file cannot read outside the root."""
    if not isinstance(name, str) or not name or "\x00" in name or "\\" in name:
        raise DataError(f"{source}: invalid trajectory name {name!r}")
    parts = PurePosixPath(name).parts
    if name.startswith("/") or os.path.isabs(name) or any(p in ("..", ".") for p in parts) or not parts:
        raise DataError(f"{source}: trajectory name {name!r} points outside the dataset root "
                        "(names are folders inside it: no '..', no absolute paths)")
    return name


def check_split_name(split: str) -> str:
    """`split` if it is one plain folder name (not '..', no '/'); DataError otherwise."""
    if (not isinstance(split, str) or not split or split in (".", "..") or "/" in split or "\\" in split
            or "\x00" in split or os.path.isabs(split)):
        raise DataError(f"invalid split name {split!r}: a split is one folder name under splits/ (no '/', no '..')")
    return split


def read_traj_names(path: str | os.PathLike) -> list[str]:
    """One trajectory name per line; blank lines and surrounding whitespace ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DataError(f"{path}: cannot read split file ({e.strerror or e})") from e
    return [check_traj_name(line.strip(), str(path)) for line in text.splitlines() if line.strip()]


def _frame_number(v, what: str) -> int:
    """An index time / offset as an int: ints and numpy ints as they are; a float (numpy or not)
    only when it is a whole number (int(10.9) would silently evaluate frame 10)."""
    if isinstance(v, (bool, str, bytes)) or not isinstance(v, numbers.Real):
        raise TypeError(f"{what} {v!r} is not a number")
    if isinstance(v, numbers.Integral):
        return int(v)
    f = float(v)
    if not f.is_integer():
        raise ValueError(f"{what} {v!r} is not a whole frame number (it would be truncated to {int(f)})"
                         if f == f and abs(f) != float("inf") else f"{what} {v!r} is not finite")
    return int(f)


def load_index(path: str | os.PathLike) -> list[tuple[str, int, int, int]]:
    """NWM test index: list of (trajectory, current_time, min_offset, max_offset)."""
    path = Path(path)
    data = safe_pickle.load(path)  # safe: restricted unpickler
    if not isinstance(data, (list, tuple)):
        raise DataError(f"{path}: expected a list of (traj, time, min_offset, max_offset), got {type(data).__name__}")
    out = []
    for i, row in enumerate(data):
        try:
            traj, t, lo, hi = row
            if not isinstance(traj, str):
                raise TypeError("want (str, int, int, int)")
            nums = [_frame_number(v, w) for v, w in ((t, "time"), (lo, "min_offset"), (hi, "max_offset"))]
        except (TypeError, ValueError) as e:
            raise DataError(f"{path}: entry {i} is not (traj, time, min_offset, max_offset): {row!r} ({e})") from None
        out.append((check_traj_name(traj, f"{path}: entry {i}"), *nums))
    return out


def validate_index(rows: list[tuple[str, int, int, int]], dataset, source: str = "index") -> list[tuple[str, int, int, int]]:
    """Check every (traj, time, min_offset, max_offset) against `dataset` (a GNMDataset): the
    trajectory exists, min_offset <= max_offset, and time and time + both offsets are frames of it.
    Returns the rows; raises DataError naming the first bad entry (a silently clipped or wrapped
    index would evaluate the wrong frames)."""
    for i, (traj, t, lo, hi) in enumerate(rows):
        try:
            n = dataset.num_frames(traj)
        except DataError as e:
            raise DataError(f"{source}: entry {i} {(traj, t, lo, hi)}: {e}") from e
        if lo > hi:
            raise DataError(f"{source}: entry {i} {(traj, t, lo, hi)}: min_offset > max_offset")
        bad = [v for v in (t, t + lo, t + hi) if not 0 <= v < n]
        if bad:
            raise DataError(f"{source}: entry {i} {(traj, t, lo, hi)} reaches frame {bad[0]} outside "
                            f"trajectory {traj!r} (frames 0..{n - 1})")
    return rows
