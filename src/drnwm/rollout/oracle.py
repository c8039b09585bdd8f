"""The oracle world model: renders the true frame at each target's commanded world pose.

It ignores the conditioning frames and relative actions entirely (it only reads
`request.target_poses`), so a rollout run with it reproduces the ground truth exactly whatever the
schedule; a wrong pose bookkeeping in a rollout or planner shows up as a wrong frame. Used to test
rollouts and planners against ground truth, and as the upper bound in planning.
"""

from __future__ import annotations

import os
from typing import Callable, Sequence

import torch

from drnwm.data.config import DatasetConfig
from drnwm.errors import ConfigError, DataError
from drnwm.rollout.api import GenerationRequest, WorldModel
from drnwm.rollout.interactive import InteractiveMixin
from drnwm.synthetic import World
from drnwm.utils.images import from_uint8

RenderFn = Callable[[torch.Tensor], torch.Tensor]  # poses (K, 3) -> images (K, 3, H, W) in [-1, 1]


class OracleWorldModel(InteractiveMixin, WorldModel):
    supports_future = True  # it accepts future anchors (and ignores them)

    def __init__(self, render_fn: RenderFn, image_size: tuple[int, int], camera=None, max_batch: int | None = None):
        self.render_fn = render_fn
        self.image_size = tuple(image_size)
        self.camera = camera
        self.max_batch = max_batch
        self.notes = ["oracle: renders the true frame at the commanded pose"]
        self.calls = 0

    @classmethod
    def from_world(cls, world, camera) -> "OracleWorldModel":
        """`world.render_many(poses (T, 3), camera)` -> (rgb uint8 (T, H, W, 3), depth)."""

        def render(poses: torch.Tensor) -> torch.Tensor:
            out = world.render_many(poses.detach().cpu().double(), camera)
            rgb = out[0] if isinstance(out, tuple) else out
            return from_uint8(rgb)

        return cls(render, (camera.height, camera.width), camera)

    @classmethod
    def from_dir(cls, root: str | os.PathLike, image_size: int | None = None) -> "OracleWorldModel":
        """A synthetic-world dataset folder (world.json + camera.json)."""
        cfg = DatasetConfig.from_dir(root)
        if cfg.camera is None:
            raise DataError(f"{root}: camera.json has no camera; the oracle needs one")
        if not (os.path.isfile(os.path.join(root, "world.json"))):
            raise DataError(f"{root}: no world.json, so this is not a synthetic-world dataset; --oracle needs one")
        world = World.load(root)
        size = image_size or cfg.image_size
        camera = cfg.camera if cfg.camera.width == size and cfg.camera.height == size else cfg.camera.resized(size, size)
        return cls.from_world(world, camera)

    def render(self, poses: torch.Tensor) -> torch.Tensor:
        return self.render_fn(poses)

    def generate(self, requests: Sequence[GenerationRequest], generator=None) -> list[torch.Tensor]:
        self.calls += 1
        if not requests:
            return []
        for r in requests:
            if r.target_poses is None:
                raise ConfigError("the oracle world model needs request.target_poses (world poses)")
        poses = torch.cat([r.target_poses for r in requests])
        images = self.render_fn(poses)
        return list(images.split([r.num_targets for r in requests]))
