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
    data = safe_pickle.load(path)
    if not isinstance(data, (list, tuple)):
        raise DataError(f"{path}: expected a list of (traj, time, min_offset, max_offset), got {type(data).__name__}")
    out = []
    for i, row in enumerate(data):
        try:
            traj, t, lo, hi = row
            out.append((str(traj), int(t), int(lo), int(hi)))
        except (TypeError, ValueError) as e:
            raise DataError(f"{path}: entry {i} is not (traj, time, min_offset, max_offset): {row!r}") from e
    return out
