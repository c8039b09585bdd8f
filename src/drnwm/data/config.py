"""Per-dataset settings: waypoint spacing, image transform, context size, camera (when known)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

from drnwm.errors import ConfigError, DataError
from drnwm.geometry.camera import Camera

MAX_JSON_BYTES = 16 * 2**20  # camera.json is < 1 kB; refuse before reading a huge one


@dataclass(frozen=True)
class DatasetConfig:
    name: str
    metric_waypoint_spacing: float
    crop_aspect: float | None = 4 / 3  # centre-crop to width/height = crop_aspect; None: no crop
    image_size: int = 224  # output is image_size x image_size (aspect squashed, as NWM)
    context_size: int = 4
    camera: Camera | None = None  # intrinsics of the stored (uncropped) frames, when known
    fps: int = 4

    def validate(self) -> "DatasetConfig":
        """ConfigError unless every number is finite and in range (spacing, sizes, fps, crop)."""
        def positive(name, v):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        positive("metric_waypoint_spacing", self.metric_waypoint_spacing)
        positive("image_size", self.image_size)
        positive("context_size", self.context_size)
        positive("fps", self.fps)
        if self.crop_aspect is not None:
            positive("crop_aspect", self.crop_aspect)
        return self

    def with_image_size(self, image_size: int | None) -> "DatasetConfig":
        return self if image_size is None else replace(self, image_size=int(image_size))

    @classmethod
    def from_dir(cls, root: str | os.PathLike, image_size: int | None = None) -> "DatasetConfig":
        """Read `root/camera.json` (synthetic world); without it, guess the dataset from the name."""
        root = Path(root)
        cam_file = root / "camera.json"
        if cam_file.is_file():
            try:
                if cam_file.stat().st_size > MAX_JSON_BYTES:
                    raise ValueError(f"{cam_file.stat().st_size} bytes, more than any camera.json ({MAX_JSON_BYTES})")
                meta = json.loads(cam_file.read_text())
                if not isinstance(meta, dict):
                    raise TypeError(f"top level is a {type(meta).__name__}, expected an object")
                cam_meta = meta.get("camera")
                if cam_meta is not None and not isinstance(cam_meta, dict):
                    raise TypeError(f"'camera' is a {type(cam_meta).__name__}, expected an object")
                camera = validate_camera(Camera.from_dict(cam_meta)) if cam_meta else None
                size = meta.get("image_size")
                cfg = cls(
                    name=str(meta.get("dataset", "synthetic")),
                    metric_waypoint_spacing=float(meta["metric_waypoint_spacing"]),
                    crop_aspect=None if meta.get("crop_aspect") is None else float(meta["crop_aspect"]),
                    image_size=int(size[0]) if size else (camera.height if camera else 224),
                    context_size=int(meta.get("context_size", 4)),
                    camera=camera,
                    fps=int(meta.get("fps", 4)),
                )
                cfg.validate()
            except (ValueError, KeyError, TypeError, ConfigError, OSError, OverflowError) as e:
                raise DataError(f"{cam_file}: malformed ({type(e).__name__}: {e})") from e
            except RecursionError:  # [[[[...]]]] nested 10**5 deep
                raise DataError(f"{cam_file}: malformed (nested too deeply)") from None
            return cfg.with_image_size(image_size)
        name = root.name.lower()
        for key in _REAL:
            if key in name:
                return get_dataset_config(key).with_image_size(image_size)
        raise DataError(
            f"{root}: no camera.json and the folder name matches no known dataset "
            f"({', '.join(_REAL)}); pass a DatasetConfig explicitly"
        )


def validate_camera(camera: Camera) -> Camera:
    """ConfigError unless the intrinsics make sense: integer sizes > 0, focal lengths > 0, every
    value a finite number (a negative or NaN focal length would silently mirror or poison F)."""
    for name in ("width", "height"):
        v = getattr(camera, name)
        if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            raise ConfigError(f"camera {name} must be an integer > 0, got {v!r}")
    for name in ("fx", "fy", "cx", "cy", "mount_height", "mount_forward", "pitch"):
        v = getattr(camera, name)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)):
            raise ConfigError(f"camera {name} must be a finite number, got {v!r}")
    for name in ("fx", "fy"):
        if getattr(camera, name) <= 0:
            raise ConfigError(f"camera {name} must be > 0, got {getattr(camera, name)!r}")
    return camera


_REAL = {
    "recon": 0.25,
    "scand": 0.38,
    "tartan_drive": 0.72,
    "sacson": 0.255,
    "huron": 0.255,
    "go_stanford": 0.12,
}


def get_dataset_config(name: str, root: str | os.PathLike | None = None) -> DatasetConfig:
    """Config of a named dataset (NWM's spacings). `synthetic` reads `root/camera.json`."""
    key = name.lower()
    if key == "synthetic":
        if root is None:
            raise ConfigError("the synthetic dataset's config comes from its camera.json: pass root=DIR")
        return DatasetConfig.from_dir(root)
    if key not in _REAL:
        raise ConfigError(f"unknown dataset {name!r}; known: {', '.join([*_REAL, 'synthetic'])}")
    return DatasetConfig(name=key, metric_waypoint_spacing=_REAL[key], crop_aspect=4 / 3)
