"""High-resolution copies of a synthetic-world dataset's frames, for geometry only.

The model sees the dataset's frames (e.g. 64 px); the epipolar masks need feature matches, and SIFT
finds a median of 6-7 past-future matches at 64 px (docs/masks.md). A real robot's camera records
more pixels than a world model is trained on, so matching on a higher-resolution copy of the same
view is the paper-like setting (NWM resizes its datasets' frames to 224 px; the masks are computed
from frames, never from depth). `GeometryFrames` renders the view of a dataset pose at `scale` x
the dataset's resolution from DIR/world.json + DIR/camera.json. Nothing 3-D leaves this class: only
RGB images and the camera of those images (the same camera, resized).
"""

from __future__ import annotations

import os
from collections import OrderedDict

import numpy as np
import torch

from drnwm.errors import ConfigError, DataError
from drnwm.geometry.reprojection import exact_flow
from drnwm.synthetic.scene import World


class _ViewCache:
    """The last `size` views (rgb, depth) of a world rendered with one camera, keyed by the pose (a
    chunk's goals share p and f, so both geometry helpers below ask for the same views repeatedly).
    size 0 = no caching."""

    def __init__(self, world: World, camera, supersample: int, size: int):
        self.world, self.camera, self.supersample, self.size = world, camera, int(supersample), int(size)
        self._views: OrderedDict = OrderedDict()

    def __call__(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """pose (3,) world (x, y, yaw) -> (uint8 (H, W, 3), camera-z float (H, W), +inf = sky)."""
        p = np.asarray(pose.detach().cpu() if isinstance(pose, torch.Tensor) else pose, np.float64).reshape(3)
        key = p.tobytes()
        if key in self._views:
            self._views.move_to_end(key)
            return self._views[key]
        view = self.world.render(p, self.camera, supersample=self.supersample)
        if self.size > 0:
            self._views[key] = view
            while len(self._views) > self.size:
                self._views.popitem(last=False)
        return view


class GeometryFrames:
    """`frame(pose) -> uint8 (s H, s W, 3)`: the dataset camera's view of `pose`, rendered at `scale` x.

    root: a synthetic-world dataset (world.json, camera.json); scale: integer >= 1; supersample:
    rays per pixel side (1 is enough at scale >= 2); the last `cache_size` views are kept (a chunk's
    goals share p and f). `camera` is the camera of the returned images.
    """

    def __init__(self, root: str | os.PathLike, scale: int, supersample: int = 1, cache_size: int = 16):
        if isinstance(scale, bool) or int(scale) != scale or scale < 1:
            raise ConfigError(f"geometry scale must be an integer >= 1, got {scale!r}")
        self.world = World.load(root)
        base = getattr(self.world, "camera", None)
        if base is None:
            raise DataError(f"{root}: no camera.json, cannot render geometry frames")
        self.scale, self.supersample, self.cache_size = int(scale), int(supersample), int(cache_size)
        self.base_camera = base
        self.camera = base.resized(base.width * self.scale, base.height * self.scale)
        self._views = _ViewCache(self.world, self.camera, self.supersample, self.cache_size)

    def frame(self, pose) -> np.ndarray:
        """pose (3,) world (x, y, yaw) -> uint8 (H, W, 3) at the geometry resolution."""
        return self._views(pose)[0]


class ExactCorrespondences:
    """`(pose_p, pose_f) -> (x_p, x_f)`: exact pixel correspondences between the views of two poses of
    a synthetic world, from its depth (PRIVILEGED 3-D information).

    For the epipolar masks' upper bound only (issue 14: "exact correspondences from the world's depth
    are allowed only as a separately labelled upper bound"): every `stride`-th pixel of p's view
    with finite depth, projected into f's view, kept where it lands inside the image and is not
    occluded there (`drnwm.geometry.reprojection.exact_flow`'s test). Coordinates are pixel centres at
    the camera's resolution, as a `drnwm.matching.Matcher` returns them. `camera` defaults to the world's.
    """

    def __init__(self, root: str | os.PathLike, camera=None, stride: int = 2, cache_size: int = 16):
        world = World.load(root)
        self.camera = camera if camera is not None else getattr(world, "camera", None)
        if self.camera is None:
            raise DataError(f"{root}: no camera.json, cannot compute exact correspondences")
        if isinstance(stride, bool) or int(stride) != stride or stride < 1:
            raise ConfigError(f"stride must be an integer >= 1, got {stride!r}")
        self.stride = int(stride)
        self._views = _ViewCache(world, self.camera, supersample=1, size=cache_size)

    def __call__(self, pose_p, pose_f) -> tuple[torch.Tensor, torch.Tensor]:
        """-> x_p, x_f (N, 2) float32 (u, v) pixel coordinates."""
        flow, valid = exact_flow(self._views(pose_p)[1], torch.as_tensor(pose_p, dtype=torch.float64),
                                 torch.as_tensor(pose_f, dtype=torch.float64), self.camera,
                                 gen_depth=self._views(pose_f)[1])
        on_grid = np.zeros_like(valid)
        on_grid[::self.stride, ::self.stride] = True
        v, u = np.nonzero(valid & on_grid)
        xp = np.stack([u, v], -1).astype(np.float64)
        xf = xp + flow[v, u]
        return torch.from_numpy(xp.astype(np.float32)), torch.from_numpy(xf.astype(np.float32))
