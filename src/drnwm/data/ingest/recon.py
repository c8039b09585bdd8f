"""RECON's released HDF5 files -> GNM trajectories (one per file, as GNM's process_recon.py).

Per file: `jackal/position` (T, 3; x, y used), `jackal/yaw` (T,) or (T, 1), `images/rgb_left` (T encoded
JPEG byte strings). RECON is already at 4 Hz and is not cut at backward motion (GNM did not).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np

from drnwm.data.ingest.common import (
    ImageOptions,
    InputSkipped,
    Trajectory,
    dataset_meta,
    decode_encoded_image,
    process_image,
    run_import,
    wrap_angle,
)

RECON_SPACING = 0.25


def recon_inputs(raw: Sequence[str | os.PathLike]) -> list[tuple[Path, str]]:
    """Files and folders (searched recursively for *.h5 / *.hdf5) -> (path, trajectory name)."""
    files: list[Path] = []
    for item in raw:
        p = Path(item)
        if p.is_dir():
            files += sorted(q for q in p.rglob("*") if q.suffix.lower() in (".h5", ".hdf5") and q.is_file())
        else:
            files.append(p)
    return [(f, f.name.split(".")[0]) for f in files]


MAX_FRAMES = 100_000  # ~7 h at 4 Hz, far beyond one RECON file (minutes); all frames are held in memory
MAX_CHUNK_BYTES = 64 * 2**20  # one HDF5 chunk is decompressed whole to read any row of it


def _dataset(f: h5py.File, name: str) -> h5py.Dataset:
    try:
        obj = f[name]
    except (KeyError, TypeError, ValueError):
        raise InputSkipped(f"missing dataset {name!r} (expected jackal/position, jackal/yaw, images/rgb_left)") from None
    if not isinstance(obj, h5py.Dataset):
        raise InputSkipped(f"{name} is a {type(obj).__name__}, not a dataset")
    return obj


def _check_chunks(ds: h5py.Dataset, name: str) -> None:
    """Refuse a dataset whose chunks decompress to more than MAX_CHUNK_BYTES (a few bytes of gzip
    can hold a chunk of zeros of hundreds of MB: reading one row decompresses all of it)."""
    if ds.chunks is not None:
        nbytes = int(np.prod(ds.chunks, dtype=np.int64)) * ds.dtype.itemsize
        if nbytes > MAX_CHUNK_BYTES:
            raise InputSkipped(f"{name} is stored in chunks of {ds.chunks} ({nbytes} bytes decompressed each, "
                               f"more than {MAX_CHUNK_BYTES}); not read")


def _numeric(ds: h5py.Dataset, name: str) -> None:
    if ds.dtype.kind not in "fiu":
        raise InputSkipped(f"{name} has dtype {ds.dtype}, expected numbers")


def recon_worker(path: Path, base: str, options: dict) -> tuple[list[Trajectory], list[str]]:
    """Shapes, dtypes and chunk sizes are checked before any data is read, and only the first n
    rows (n = the smallest of the three lengths, at most MAX_FRAMES) of each dataset are read: a
    dataset's shape is only a claim (a file of a few kB can declare 30 million fill-value rows)."""
    opts = ImageOptions(**options["image"])
    warnings: list[str] = []
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputSkipped(f"not a readable HDF5 file ({e})") from e
    with f:
        pos_ds = _dataset(f, "jackal/position")
        yaw_ds = _dataset(f, "jackal/yaw")
        images = _dataset(f, "images/rgb_left")
        if pos_ds.ndim != 2 or pos_ds.shape[1] < 2:
            raise InputSkipped(f"jackal/position has shape {pos_ds.shape}, expected (T, 3)")
        if not (yaw_ds.ndim == 1 or (yaw_ds.ndim == 2 and yaw_ds.shape[1] == 1)):
            # flattening (T, 3) would interleave three angles as one heading per frame
            raise InputSkipped(f"jackal/yaw has shape {yaw_ds.shape}, expected (T,) (one heading per frame, radians)")
        if images.ndim != 1:
            raise InputSkipped(f"images/rgb_left has shape {images.shape}, expected (T,) (one encoded image per frame)")
        if images.dtype.itemsize > MAX_CHUNK_BYTES:  # a fixed-size element is allocated whole, fill value or not
            raise InputSkipped(f"images/rgb_left has elements of {images.dtype.itemsize} bytes (dtype "
                               f"{images.dtype}), more than {MAX_CHUNK_BYTES}; not read")
        _numeric(pos_ds, "jackal/position")
        _numeric(yaw_ds, "jackal/yaw")
        for ds, name in ((pos_ds, "jackal/position"), (yaw_ds, "jackal/yaw"), (images, "images/rgb_left")):
            _check_chunks(ds, name)
        n_pos, n_yaw, n_images = pos_ds.shape[0], yaw_ds.shape[0], images.shape[0]
        n = min(n_pos, n_yaw, n_images)
        if n > MAX_FRAMES:
            raise InputSkipped(f"the file claims {n} frames (position {n_pos}, yaw {n_yaw}, images {n_images}), "
                               f"more than {MAX_FRAMES} (about {MAX_FRAMES / 4 / 3600:.0f} h at 4 Hz); not read")
        if n != n_pos or n != n_yaw or n != n_images:
            warnings.append(f"lengths differ (position {n_pos}, yaw {n_yaw}, images {n_images}); kept {n}")
        if n < options["min_frames"]:
            raise InputSkipped(f"only {n} frames (< --min-frames {options['min_frames']})")
        try:
            position = np.asarray(pos_ds[:n, :2], dtype=np.float64)
            yaw = np.asarray(yaw_ds[:n] if yaw_ds.ndim == 1 else yaw_ds[:n, 0], dtype=np.float64)
        except OSError as e:
            raise InputSkipped(f"cannot read ({e})") from e
        if not (np.isfinite(position).all() and np.isfinite(yaw).all()):
            raise InputSkipped("non-finite position or yaw values")
        jpegs = []
        for i in range(n):
            try:
                jpegs.append(process_image(decode_encoded_image(images[i]), opts))
            except (ValueError, OSError, TypeError) as e:
                raise InputSkipped(f"frame {i}: {e}") from e
    return [Trajectory(base, jpegs, position, wrap_angle(yaw))], warnings


def import_recon(
    raw: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    size: tuple[int, int] = (320, 240),
    workers: int = 1,
    min_frames: int = 8,
    progress: bool = True,
    overwrite_camera: bool = False,
) -> dict:
    """Import RECON HDF5 files (or folders of them) into OUT_DIR. Returns the summary dict.
    An OUT_DIR/camera.json with other settings is a DataError unless `overwrite_camera`."""
    inputs = recon_inputs(raw)
    options = {
        "image": {"width": size[0], "height": size[1], "crop": True},
        "min_frames": int(min_frames),
    }
    return run_import(recon_worker, inputs, out_dir, options, workers, "recon", progress,
                      meta=dataset_meta("recon", RECON_SPACING), overwrite_camera=overwrite_camera)

