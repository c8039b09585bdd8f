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


def recon_worker(path: Path, base: str, options: dict) -> tuple[list[Trajectory], list[str]]:
    opts = ImageOptions(**options["image"])
    warnings: list[str] = []
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputSkipped(f"not a readable HDF5 file ({e})") from e
    with f:
        try:
            position = np.asarray(f["jackal"]["position"][()], dtype=np.float64)
            yaw = np.asarray(f["jackal"]["yaw"][()], dtype=np.float64)
            images = f["images"]["rgb_left"]
            n_images = images.shape[0]
        except KeyError as e:
            raise InputSkipped(f"missing dataset {e} (expected jackal/position, jackal/yaw, images/rgb_left)") from e
        except OSError as e:
            raise InputSkipped(f"cannot read ({e})") from e
        if position.ndim != 2 or position.shape[1] < 2:
            raise InputSkipped(f"jackal/position has shape {position.shape}, expected (T, 3)")
        if yaw.ndim == 2 and yaw.shape[1] == 1:
            yaw = yaw[:, 0]
        if yaw.ndim != 1:  # flattening (T, 3) would interleave three angles as one heading per frame
            raise InputSkipped(f"jackal/yaw has shape {yaw.shape}, expected (T,) (one heading per frame, radians)")
        n = min(len(position), len(yaw), n_images)
        if n != len(position) or n != len(yaw) or n != n_images:
            warnings.append(f"lengths differ (position {len(position)}, yaw {len(yaw)}, images {n_images}); kept {n}")
        position, yaw = position[:n, :2], yaw[:n]
        if not (np.isfinite(position).all() and np.isfinite(yaw).all()):
            raise InputSkipped("non-finite position or yaw values")
        if n < options["min_frames"]:
            raise InputSkipped(f"only {n} frames (< --min-frames {options['min_frames']})")
        jpegs = []
        for i in range(n):
            try:
                jpegs.append(process_image(decode_encoded_image(images[i]), opts))
            except (ValueError, OSError) as e:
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

