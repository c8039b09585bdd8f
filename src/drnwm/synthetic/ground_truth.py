"""The synthetic world's true geometry at dataset poses, for the metrics that need it (the
ground-truth reprojection error and the exact-flow EPE of `drnwm eval`):

    truth = ground_truth_geometry(root, camera)
    if truth.available:
        depth = truth.depth(pose)   # float32 (H, W) camera z at the dataset camera's resolution
    else:
        print(truth.reason)         # why there is none (a real dataset, an unreadable world.json)
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from drnwm.errors import DataError
from drnwm.synthetic.scene import World

NO_WORLD = "ground-truth geometry needs a synthetic-world dataset (world.json + camera)"


class GroundTruthGeometry:
    """True depth of a synthetic world at any pose (cached by pose), or none: `reason` says why."""

    def __init__(self, world: World | None, camera, reason: str = ""):
        self.world, self.camera, self.reason = world, camera, reason
        self._cache: dict = {}

    @property
    def available(self) -> bool:
        return self.world is not None

    def depth(self, pose: torch.Tensor) -> torch.Tensor:
        """pose (3,) world (x, y, yaw) -> float32 (H, W) camera-z depth (+inf = sky)."""
        if self.world is None:
            raise DataError(f"no ground-truth depth: {self.reason}")
        key = tuple(round(float(v), 9) for v in pose)
        if key not in self._cache:
            _, d = self.world.render(pose.double().numpy(), self.camera)
            self._cache[key] = torch.from_numpy(np.asarray(d, dtype=np.float32))
        return self._cache[key]


def ground_truth_geometry(root: str | os.PathLike, camera) -> GroundTruthGeometry:
    """The true geometry of the dataset at `root` seen through `camera` (the dataset's). A dataset
    without it (no world.json or no camera, a world that does not load) gets an unavailable one
    with the reason, never an error: the metrics that need it are reported as unavailable."""
    if camera is None or not (Path(root) / "world.json").is_file():
        return GroundTruthGeometry(None, camera, NO_WORLD)
    try:
        world = World.load(root)
    except Exception as e:  # noqa: BLE001 - reported, never fatal
        return GroundTruthGeometry(None, camera, f"could not load the synthetic world: {e}")
    return GroundTruthGeometry(world, camera)
