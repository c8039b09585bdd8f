"""Synthetic world rendering speed on ONE core: frames per second at 224x224 and 64x64.

torch and numpy run single-threaded (OMP/BLAS threads set to 1 before numpy is imported when
this file is run by `benchmarks/run.py` in a fresh process; the renderer uses no BLAS anyway:
ray casting is elementwise numpy). Reports CPU-time fps (robust to other load on the machine)
and wall-clock fps, plus the time to write a 40 x 80-frame dataset at 64 px (extrapolated).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402


def run(quick: bool = False) -> list[dict]:
    from drnwm.synthetic import World, default_camera

    torch.set_num_threads(1)
    world = World.from_seed(0)
    poses = world.sample_trajectory(80, np.random.default_rng(0))
    rows = []
    for size, n in ((224, 4 if quick else 16), (64, 40 if quick else 160)):
        cam = default_camera(size)
        world.render_many(poses[:2], cam)  # warm-up
        idx = np.arange(n) % len(poses)
        c0, w0 = time.process_time(), time.perf_counter()
        world.render_many(poses[idx], cam)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        rows.append({"metric": f"render_fps_{size}", "value": n / cpu, "unit": "frames/s (cpu)",
                     "wall_fps": n / wall, "frames": n, "supersample": 2})
        if size == 64:
            t0 = time.process_time()
            world.sample_trajectory(80, np.random.default_rng(1))
            traj_s = time.process_time() - t0
            rows.append({"metric": "dataset_40x80_64px_est", "value": 40 * (80 / (n / cpu) + traj_s),
                         "unit": "s (cpu, render + trajectories, no JPEG)", "frames": 3200})
    return rows
