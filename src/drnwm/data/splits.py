"""Split files (`traj_names.txt`) and NWM's test index files (`time.pkl`, `rollout.pkl`, ...)."""

from __future__ import annotations

import os
from pathlib import Path

from drnwm.data import safe_pickle
from drnwm.errors import DataError


def read_traj_names(path: str | os.PathLike) -> list[str]:
    """One trajectory name per line; blank lines and surrounding whitespace ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DataError(f"{path}: cannot read split file ({e.strerror or e})") from e
    return [line.strip() for line in text.splitlines() if line.strip()]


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
            if not isinstance(traj, str) or any(isinstance(v, (bool, float, str, bytes)) for v in (t, lo, hi)):
                raise TypeError("want (str, int, int, int)")
            out.append((traj, int(t), int(lo), int(hi)))
        except (TypeError, ValueError) as e:
            raise DataError(f"{path}: entry {i} is not (traj, time, min_offset, max_offset): {row!r}") from e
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
