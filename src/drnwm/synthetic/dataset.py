"""Write a synthetic-world dataset in exactly the GNM layout (written by `drnwm.data.layout`).

DIR/<traj>/{0..T-1}.jpg, DIR/<traj>/traj_data.pkl, DIR/camera.json, DIR/world.json,
DIR/splits/{train,test}/traj_names.txt. Same arguments -> same bytes: every random choice comes
from seeded numpy generators, JPEGs are written by PIL at a fixed quality without metadata, the
pickle is protocol 4 of plain numpy arrays, JSON is written with sorted keys.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from drnwm.data import layout
from drnwm.data.partition import DEFAULT_VAL_FRACTION, SPLITS, partition, seeded_order
from drnwm.errors import ConfigError, DataError
from drnwm.synthetic.scene import World, default_camera
from drnwm.synthetic.trajectory import DT
from drnwm.utils.io import atomic_write_json

FPS = 4
JPEG_QUALITY = 95
# Mean distance per frame of the sampler's motion while moving (0.121 m measured over 20 trajectories,
# i.e. ~0.48 m/s; RECON uses 0.25 m): see docs/world.md for the command.
METRIC_WAYPOINT_SPACING = 0.12
# Per motion profile: mean distance per frame while moving (> 1 cm), measured over 64 trajectories of
# 100 frames by `python lab/measure_spacing.py --profile P` (docs/world.md).
PROFILE_SPACING = {"classic": METRIC_WAYPOINT_SPACING, "arcs": 0.137}


def _jpeg_bytes(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=JPEG_QUALITY, subsampling=0, optimize=False)
    return buf.getvalue()


def _render_jpegs(world: World, poses: np.ndarray, camera, size: int, bar):
    """The JPEG bytes of every frame along `poses`, rendered a few at a time."""
    chunk = max(1, 4096 // size)
    for a in range(0, len(poses), chunk):
        rgb, _ = world.render_many(poses[a:a + chunk], camera)
        for img in rgb:
            yield _jpeg_bytes(img)
        bar.update(len(rgb))


def traj_name(i: int) -> str:
    return f"traj_{i:04d}"


_TRAJ_RE = re.compile(r"^traj_\d{4,}$")
_TMP_RE = re.compile(r"^\.traj_\d{4,}\..+\.tmp$")  # tempfile.mkdtemp(prefix=".traj_NNNN.", suffix=".tmp")


def _remove_leftovers(out: Path, keep: set[str]) -> list[str]:
    """In a synthetic dataset being regenerated: remove the `.traj_*.tmp` folders a killed run left
    and the generated trajectories (traj_NNNN) that the new run does not write. Returns their names."""
    removed = []
    for p in sorted(out.iterdir()):
        if p.is_dir() and not p.is_symlink() and (_TMP_RE.match(p.name) or (_TRAJ_RE.match(p.name) and p.name not in keep)):
            shutil.rmtree(p)
            removed.append(p.name)
    return removed


def split_names(names: list[str], test_fraction: float, seed: int,
                val_fraction: float = DEFAULT_VAL_FRACTION) -> dict[str, list[str]]:
    """Deterministic train / val / test split (`drnwm.data.partition`): round(n * fraction) test and
    validation trajectories (>= 1 each when the fraction > 0 and there are enough), chosen by a
    seeded shuffle; the test set does not depend on val_fraction. Each list sorted."""
    try:
        return partition(names, seeded_order(len(names), [int(seed), 0x5B117]), test_fraction, val_fraction)
    except ConfigError as e:
        raise DataError(str(e)) from None


def generate_dataset(out: str | os.PathLike, trajectories: int, frames: int = 80, size: int = 64, seed: int = 0,
                     test_fraction: float = 0.2, world_seed: int | None = None, progress: bool = True,
                     profile: str = "classic", val_fraction: float = DEFAULT_VAL_FRACTION, **world_params) -> dict:
    """Render `trajectories` trajectories of `frames` frames at `size` x `size` into `out`.

    Returns a summary dict: out, trajectories, frames (total), metres (driven in total), seconds,
    train / val / test counts, image_size, world_seed.
    """
    if trajectories < 1 or frames < 2 or size < 8:
        raise DataError(f"need trajectories >= 1, frames >= 2, size >= 8 (got {trajectories}, {frames}, {size})")
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / "world.json").is_file():
        raise DataError(f"{out} exists, is not empty and is not a synthetic dataset; refusing to write into it")
    split_names([traj_name(i) for i in range(trajectories)], test_fraction, seed, val_fraction)  # checked first
    if profile not in PROFILE_SPACING:
        raise DataError(f"unknown motion profile {profile!r}; known: {sorted(PROFILE_SPACING)}")
    out.mkdir(parents=True, exist_ok=True)
    names = [traj_name(i) for i in range(trajectories)]
    _remove_leftovers(out, set(names))  # a run with fewer trajectories must not keep the old ones
    t0 = time.time()
    world_seed = seed if world_seed is None else int(world_seed)
    world = World.from_seed(world_seed, **world_params)
    camera = default_camera(size)
    atomic_write_json(out / "world.json", world.to_dict())
    layout.write_camera_json(out, {
        "dataset": "synthetic",
        "camera": camera.to_dict(),
        "fps": FPS,
        "metric_waypoint_spacing": PROFILE_SPACING[profile],
        "motion_profile": profile,
        "image_size": [size, size],
        "mounting": {"height": camera.mount_height, "forward": camera.mount_forward, "pitch": camera.pitch,
                     "frame": "robot: x forward, y left, z up; camera: OpenCV, pitched down by `pitch` rad"},
    })
    metres = 0.0
    bar = tqdm(total=trajectories * frames, desc="rendering", unit="frame", disable=not progress)
    for i, name in enumerate(names):
        poses = world.sample_trajectory(frames, np.random.default_rng([int(seed), 0x7A1, i]), profile=profile)
        metres += float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum())
        layout.write_trajectory(out, name, _render_jpegs(world, poses, camera, size, bar), poses[:, :2], poses[:, 2],
                                tmp_prefix=f".{name}.", tmp_suffix=".tmp")
    bar.close()
    splits = split_names(names, test_fraction, seed, val_fraction)
    for split in SPLITS:
        layout.write_traj_names(out, split, splits[split])
    return {
        "out": str(out), "trajectories": trajectories, "frames": trajectories * frames,
        "frames_per_trajectory": frames, "metres": metres, "seconds": time.time() - t0,
        **{split: len(splits[split]) for split in SPLITS}, "image_size": [size, size], "world_seed": world_seed,
        "duration_s_per_trajectory": (frames - 1) * DT, "motion_profile": profile,
    }



