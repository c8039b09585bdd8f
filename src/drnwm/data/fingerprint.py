"""Cheap fingerprints of the files a cache was built from (latent cache, mask cache).

A trajectory's fingerprint hashes (name, size, mtime_ns) of its pose file and of every frame file
(`<i>.jpg`), so regenerating, editing, adding or removing any of them changes it, without reading
the pixels. A cache records the fingerprint of each trajectory it holds and reuses (or accepts)
an entry only while the fingerprint is unchanged.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Iterable

from drnwm.data.layout import FRAME_FILE_RE, POSE_FILE, frame_name
from drnwm.errors import DataError
from drnwm.utils.fingerprint import content_fingerprint, stat_line


def trajectory_fingerprint(root: str | os.PathLike, traj: str) -> str:
    """sha256 (hex, 32 chars) of the (name, size, mtime_ns) of `root/traj`'s frames and pose file."""
    tdir = Path(root) / traj
    lines = []
    try:
        with os.scandir(tdir) as it:
            for entry in it:
                if entry.name == POSE_FILE or FRAME_FILE_RE.match(entry.name):
                    lines.append(stat_line(entry.name, entry.stat()))
    except OSError as e:
        raise DataError(f"trajectory {traj!r}: cannot list {tdir} to fingerprint it ({e.strerror or e})") from e
    h = hashlib.sha256()
    for line in sorted(lines):
        h.update(line.encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:32]


DATASET_FILES = ("camera.json", "world.json")  # dataset-level files that change what a case reads


def cases_fingerprint(root: str | os.PathLike, cases: Iterable, horizon: int, num_context: int) -> str:
    """sha256 (hex, 32 chars) of the contents of every file the cases read: each case's frames
    t-N+1 .. t+horizon and its trajectory's pose file, plus the dataset's camera.json / world.json.
    `cases`: objects with .traj / .time (RolloutCase) or (traj, time) pairs. A set of files: the
    order of the cases does not change it. A missing file counts as such (it is not an error here)."""
    root = Path(root)
    files = set()
    for c in cases:
        traj, t = (c.traj, c.time) if hasattr(c, "traj") else c
        traj, t = str(traj), int(t)
        files.add((traj, POSE_FILE))
        files.update((traj, frame_name(i)) for i in range(t - num_context + 1, t + horizon + 1))
    entries = [(name, root / name) for name in DATASET_FILES] + [(f"{t}/{n}", root / t / n) for t, n in sorted(files)]
    h = hashlib.sha256()
    for rel, path in entries:
        # is_file: a FIFO or folder in the dataset is never opened (it would block or fail)
        fp = content_fingerprint(path) if path.is_file() else None
        h.update(f"{rel}\0{fp}\n".encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:32]
