"""Measure a motion profile's statistics (the waypoint spacing written into camera.json).

    python lab/measure_spacing.py --profile arcs [--trajectories 64 --frames 100 --seed 0]

Prints the mean distance per frame while moving (> 1 cm per frame), the share of frames moving
less than 1 cm, and the mean |dyaw| per frame. No rendering: poses only.
"""

from __future__ import annotations

import argparse

import numpy as np

from drnwm.synthetic import World


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="arcs")
    ap.add_argument("--trajectories", type=int, default=64)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    world = World.from_seed(a.seed)
    steps, dyaws = [], []
    for i in range(a.trajectories):
        poses = world.sample_trajectory(a.frames, np.random.default_rng([a.seed, 0x7A1, i]), profile=a.profile)
        steps.append(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))
        dyaws.append(np.abs((np.diff(poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi))
    steps, dyaws = np.concatenate(steps), np.concatenate(dyaws)
    moving = steps > 0.01
    print(f"profile {a.profile}: {a.trajectories} x {a.frames} frames")
    print(f"mean distance per frame while moving: {steps[moving].mean():.3f} m ({steps[moving].mean() * 4:.2f} m/s)")
    print(f"frames moving < 1 cm: {100 * (~moving).mean():.1f}%")
    print(f"mean |dyaw| per frame: {dyaws.mean():.3f} rad")


if __name__ == "__main__":
    main()
