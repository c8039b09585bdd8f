"""A tiny GNM-format dataset for tests (any module's): random smooth poses and images, written
through `drnwm.data.layout`."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from PIL import Image

from drnwm.data import layout


def make_tiny_dataset(
    root: str | os.PathLike,
    n_traj: int = 2,
    length: int | list[int] = 12,
    size: tuple[int, int] = (16, 16),  # (width, height) of the stored JPEGs
    seed: int = 0,
    spacing: float = 0.25,
    camera_json: bool = True,
    splits: dict[str, list[str]] | None = None,
) -> list[str]:
    """Write `root/traj_{i}/{0..T-1}.jpg` + traj_data.pkl (+ camera.json, splits). Returns the names.

    Images are smooth colour gradients shifted per frame (JPEG-friendly); poses move forward with
    a random turn rate, so relative poses are non-trivial.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    lengths = length if isinstance(length, list) else [length] * n_traj
    names = [f"traj_{i}" for i in range(n_traj)]
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    for name, T in zip(names, lengths):
        yaw = np.cumsum(rng.uniform(-0.3, 0.3, T)) + rng.uniform(-np.pi, np.pi)
        step = rng.uniform(0.05, 0.4, T)
        pos = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], 1), 0)
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        base = rng.uniform(0, 255, 3)
        jpegs = []
        for i in range(T):
            img = np.stack([(xx * 8 + i * 5 + base[0]) % 256, (yy * 8 + base[1]) % 256,
                            np.full_like(xx, (base[2] + 7 * i) % 256)], -1).astype(np.uint8)
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="JPEG", quality=95)
            jpegs.append(buf.getvalue())
        layout.write_trajectory(root, name, jpegs, pos, yaw)
    if camera_json:
        cam = {"width": w, "height": h, "fx": float(w), "fy": float(w), "cx": (w - 1) / 2, "cy": (h - 1) / 2,
               "mount_height": 0.5, "mount_forward": 0.0, "pitch": 0.0}
        layout.write_camera_json(root, {"dataset": "synthetic", "camera": cam, "fps": 4,
                                        "metric_waypoint_spacing": spacing, "image_size": [h, w]})
    for split, trajs in (splits or {}).items():
        layout.write_traj_names(root, split, trajs)
    return names
