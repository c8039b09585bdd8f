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
        self._cache: OrderedDict = OrderedDict()

    def frame(self, pose) -> np.ndarray:
        """pose (3,) world (x, y, yaw) -> uint8 (H, W, 3) at the geometry resolution."""
        p = np.asarray(pose.detach().cpu() if isinstance(pose, torch.Tensor) else pose, np.float64).reshape(3)
        key = p.tobytes()
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        rgb, _ = self.world.render(p, self.camera, supersample=self.supersample)
        if self.cache_size > 0:
            self._cache[key] = rgb
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return rgb


class ExactCorrespondences:
    """`(pose_p, pose_f) -> (x_p, x_f)`: exact pixel correspondences between the views of two poses of
    a synthetic world, from its depth (PRIVILEGED 3-D information).

    For the epipolar masks' upper bound only (issue 14: "exact correspondences from the world's depth
    are allowed only as a separately labelled upper bound"): every `stride`-th pixel of p's view
    with finite depth, projected into f's view, kept where it lands inside the image and is not
    occluded there (`drnwm.eval.flow.exact_flow`'s test). Coordinates are pixel centres at the
    camera's resolution, as a `drnwm.matching.Matcher` returns them. `camera` defaults to the world's.
    """

    def __init__(self, root: str | os.PathLike, camera=None, stride: int = 2, cache_size: int = 16):
        self.world = World.load(root)
        self.camera = camera if camera is not None else getattr(self.world, "camera", None)
        if self.camera is None:
            raise DataError(f"{root}: no camera.json, cannot compute exact correspondences")
        if isinstance(stride, bool) or int(stride) != stride or stride < 1:
            raise ConfigError(f"stride must be an integer >= 1, got {stride!r}")
        self.stride, self.cache_size = int(stride), int(cache_size)
        self._depth: OrderedDict = OrderedDict()

    def depth(self, pose) -> np.ndarray:
        """camera-z (H, W) of the view of `pose` (+inf = sky), cached (a chunk's goals share p and f)."""
        p = np.asarray(pose.detach().cpu() if isinstance(pose, torch.Tensor) else pose, np.float64).reshape(3)
        key = p.tobytes()
        if key not in self._depth:
            self._depth[key] = self.world.render(p, self.camera, supersample=1)[1]
            while len(self._depth) > self.cache_size:
                self._depth.popitem(last=False)
        self._depth.move_to_end(key)
        return self._depth[key]

    def __call__(self, pose_p, pose_f) -> tuple[torch.Tensor, torch.Tensor]:
        """-> x_p, x_f (N, 2) float32 (u, v) pixel coordinates."""
        pp = torch.as_tensor(np.asarray(pose_p, np.float64) if not isinstance(pose_p, torch.Tensor) else pose_p,
                             dtype=torch.float64)
        pf = torch.as_tensor(np.asarray(pose_f, np.float64) if not isinstance(pose_f, torch.Tensor) else pose_f,
                             dtype=torch.float64)
        flow, valid = exact_flow(self.depth(pp), pp, pf, self.camera, gen_depth=self.depth(pf))
        h, w = valid.shape
        grid = np.zeros_like(valid)
        grid[::self.stride, ::self.stride] = True
        v, u = np.nonzero(valid & grid)
        xp = np.stack([u, v], -1).astype(np.float64)
        xf = xp + flow[v, u]
        return torch.from_numpy(xp.astype(np.float32)), torch.from_numpy(xf.astype(np.float32))
