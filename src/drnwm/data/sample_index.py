"""On-disk cache of the valid (trajectory, time) samples, so a training start does not re-read
every traj_data.pkl.

The cache file `<cache_dir>/index-<key>.json` is keyed by a sha256 of
- the dataset's content signature: the trajectory names, and for each the traj_data.pkl size and
  mtime_ns and the trajectory folder's mtime_ns (which changes when frames are added or removed);
- the sampling settings (kind, context, margins, ...).
It stores each trajectory's frame count and its valid time range [start, stop).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Callable

from drnwm.errors import DataError
from drnwm.utils.io import atomic_write_json

log = logging.getLogger(__name__)
CACHE_VERSION = 1


def content_signature(dataset, trajectories: list[str]) -> list:
    """Cheap fingerprint of the trajectories (stat calls only, no file reads)."""
    sig = []
    for traj in trajectories:
        tdir = dataset.root / traj
        try:
            ps, ds = (tdir / "traj_data.pkl").stat(), tdir.stat()
        except OSError as e:
            raise DataError(f"trajectory {traj!r}: cannot stat {tdir} ({e.strerror or e})") from e
        sig.append([traj, ps.st_size, ps.st_mtime_ns, ds.st_mtime_ns])
    return sig


def cache_key(signature: list, settings: dict) -> str:
    blob = json.dumps({"v": CACHE_VERSION, "content": signature, "settings": settings}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def build_sample_index(
    dataset,
    trajectories: list[str],
    settings: dict,
    valid_range: Callable[[int], tuple[int, int]],
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
) -> tuple[list[tuple[str, int]], dict[str, int]]:
    """-> (samples [(traj, t)], frame counts {traj: T}). `valid_range(T) -> (start, stop)`.

    Trajectories too short for the settings contribute no samples. The frame counts are also
    pushed into `dataset._num_frames` so later reads skip the listing.
    """
    cache_path = None
    if use_cache:
        cache_dir = Path(cache_dir) if cache_dir is not None else dataset.root / ".drnwm-cache"
        key = cache_key(content_signature(dataset, trajectories), settings)
        cache_path = cache_dir / f"index-{key}.json"
    lengths: dict[str, int] | None = None
    ranges: dict[str, list[int]] | None = None
    if cache_path is not None and cache_path.is_file():
        try:
            blob = json.loads(cache_path.read_text())
            lengths = {str(k): int(v) for k, v in blob["lengths"].items()}
            ranges = {str(k): [int(a), int(b)] for k, (a, b) in blob["ranges"].items()}
        except (ValueError, KeyError, TypeError, OSError):
            log.warning("ignoring corrupt sample-index cache %s", cache_path)
            lengths = ranges = None
    if lengths is None or ranges is None or set(lengths) != set(trajectories):
        lengths, ranges = {}, {}
        for traj in trajectories:
            n = dataset.num_frames(traj)
            lengths[traj] = n
            start, stop = valid_range(n)
            if stop > start:
                ranges[traj] = [start, stop]
        if cache_path is not None:
            try:
                atomic_write_json(cache_path, {"version": CACHE_VERSION, "settings": settings, "lengths": lengths, "ranges": ranges}, indent=None)
            except OSError as e:  # a read-only dataset still works, just without the cache
                log.warning("could not write sample-index cache %s: %s", cache_path, e)
    dataset._num_frames.update(lengths)
    samples = [(traj, t) for traj in trajectories if traj in ranges for t in range(*ranges[traj])]
    return samples, lengths
