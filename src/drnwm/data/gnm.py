"""Reader for GNM-format trajectory datasets (RECON, SCAND, SACSoN/HuRoN, TartanDrive, go_stanford
as processed for NWM, and the synthetic world).

Layout: `root/<traj>/{0..T-1}.jpg` + `root/<traj>/traj_data.pkl` = dict(position (T, 2), yaw (T,)).
Every problem raises `DataError` naming the trajectory (and frame). Poses are cached in memory.
"""

from __future__ import annotations

import os
import stat
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image

from drnwm.data.config import DatasetConfig
from drnwm.data.layout import (FRAME_FILE_RE, MAX_POSES, POSE_FILE, check_split_name, check_traj_name,  # noqa: F401
                               frame_name, parse_traj_data, read_poses, read_traj_names)
from drnwm.errors import DataError
from drnwm.geometry.camera import Camera
from drnwm.utils.images import from_uint8
from drnwm.utils.io import NotRegularFileError, open_regular


def noncanonical_frame_names(names) -> list[str]:
    """Digit-named .jpg files that are not how frame i is named (f"{i}.jpg"): `05.jpg`. The reader
    opens `5.jpg` for frame 5, so such a file is either ignored or shadows / duplicates a frame."""
    return sorted(n for n in names if (m := FRAME_FILE_RE.match(n)) and n != f"{int(m.group(1))}.jpg")


def crop_box(width: int, height: int, aspect: float | None) -> tuple[int, int, int, int]:
    """Centre crop (left, top, crop_w, crop_h) to width/height = aspect (torchvision's rounding)."""
    if aspect is None:
        return 0, 0, width, height
    if width > height * aspect:
        cw, ch = int(round(height * aspect)), height
    else:
        cw, ch = width, int(round(width / aspect))
    return int(round((width - cw) / 2)), int(round((height - ch) / 2)), cw, ch


def transform_image(img: Image.Image, crop_aspect: float | None, size: int) -> torch.Tensor:
    """PIL RGB image -> float32 (3, size, size) in [-1, 1]: centre-crop to aspect, then resize to a
    square (aspect squashed, as NWM) with PIL's antialiased bilinear filter."""
    left, top, cw, ch = crop_box(img.width, img.height, crop_aspect)
    if (cw, ch) != (img.width, img.height):
        img = img.crop((left, top, left + cw, top + ch))
    if img.size != (size, size):
        img = img.resize((size, size), Image.BILINEAR)
    return from_uint8(np.asarray(img))


_SIXTEEN_BIT = ("I;16", "I;16L", "I;16B", "I;16N")
_PIL_TO_RGB = ("RGBA", "RGBX", "RGBa", "L", "LA", "La", "1", "CMYK", "YCbCr", "HSV")  # PIL converts these exactly


def frame_mode_problem(mode: str) -> str | None:
    """Why frames of PIL mode `mode` are refused (None: they are read, see to_rgb)."""
    if mode == "RGB" or mode in _SIXTEEN_BIT or mode == "I" or mode in ("P", "PA") or mode in _PIL_TO_RGB:
        return None
    what = "32-bit float" if mode == "F" else f"PIL mode {mode!r}"
    return f"{what} images are not supported as frames (their value range is ambiguous); store 8-bit RGB frames"


def to_rgb(im: Image.Image, source: str) -> Image.Image:
    """A decoded frame of any supported mode -> 8-bit RGB, without silent loss of the picture.

    16-bit grey (I;16*, and I holding values in [0, 65535], as PNG / TIFF decode to) is scaled
    to 8 bits (v >> 8, as PIL does for 16-bit RGB PNGs) instead of being clipped to white by
    `convert("RGB")`; palette images go through RGBA (transparency honoured, then dropped);
    alpha is dropped as NWM's `convert("RGB")` does; CMYK / YCbCr / 1-bit / grey use PIL's
    conversions. Anything else (32-bit float, ...) is a DataError naming `source`.
    """
    mode = im.mode
    if mode == "RGB":
        return im
    problem = frame_mode_problem(mode)
    if problem is not None:
        raise DataError(f"{source}: {problem}")
    if mode in _SIXTEEN_BIT or mode == "I":
        arr = np.asarray(im)
        if arr.size and (int(arr.min()) < 0 or int(arr.max()) > 65535):
            raise DataError(f"{source}: 32-bit integer image with values outside [0, 65535]; store 8-bit RGB frames")
        grey = (arr.astype(np.uint32) >> 8).astype(np.uint8)
        return Image.fromarray(np.repeat(grey[..., None], 3, axis=2))
    try:
        return (im.convert("RGBA") if mode in ("P", "PA") else im).convert("RGB")
    except ValueError as e:
        raise DataError(f"{source}: cannot convert a {mode} image to RGB ({e})") from e


def transform_camera(camera: Camera, crop_aspect: float | None, size: int) -> Camera:
    """The camera of the stored frames, after the same centre crop and resize as the images."""
    left, top, cw, ch = crop_box(camera.width, camera.height, crop_aspect)
    cropped = replace(camera, width=cw, height=ch, cx=camera.cx - left, cy=camera.cy - top)
    return cropped.resized(size, size)


def count_frames(traj_dir: Path) -> int:
    """Number of `<i>.jpg` files in a trajectory folder. A digit-named file that is not `<i>.jpg`
    (`05.jpg`, beside or instead of `5.jpg`) is a DataError: which frame it is would be ambiguous."""
    try:
        names = [name for name in os.listdir(traj_dir) if FRAME_FILE_RE.match(name)]
    except OSError as e:
        raise DataError(f"{traj_dir}: cannot list trajectory folder ({e.strerror or e})") from e
    odd = noncanonical_frame_names(names)
    if odd:
        raise DataError(f"{traj_dir}: frame file(s) {', '.join(odd[:5])}{' ...' if len(odd) > 5 else ''} are not named "
                        "<i>.jpg without leading zeros (frame 5 is 5.jpg); rename or remove them, the frame they "
                        "stand for is ambiguous")
    return len(names)


class GNMDataset:
    """A GNM-format dataset on disk. Frames are read lazily; poses are cached per trajectory."""

    def __init__(
        self,
        root: str | os.PathLike,
        config: DatasetConfig | None = None,
        splits_dir: str | os.PathLike | None = None,
        image_size: int | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: dataset folder does not exist")
        self.config = (config or DatasetConfig.from_dir(self.root)).with_image_size(image_size)
        self.splits_dir = Path(splits_dir) if splits_dir is not None else None
        self._poses: dict[str, torch.Tensor] = {}
        self._num_frames: dict[str, int] = {}

    # ---- trajectories and splits
    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def camera(self) -> Camera | None:
        """Camera of the transformed frames (crop + resize applied); None when unknown."""
        if self.config.camera is None:
            return None
        return transform_camera(self.config.camera, self.config.crop_aspect, self.config.image_size)

    def split_dirs(self) -> list[Path]:
        """Folders holding `<split>/traj_names.txt`, searched in this order."""
        return ([self.splits_dir] if self.splits_dir is not None else []) + [self.root / "splits"]

    def splits(self) -> list[str]:
        """Names of the splits that have a traj_names.txt (in any split folder)."""
        found = set()
        for d in self.split_dirs():
            if d.is_dir():
                found.update(p.parent.name for p in d.glob("*/traj_names.txt") if p.is_file())
        return sorted(found)

    def split_file(self, split: str) -> Path:
        check_split_name(split)
        candidates = [d / split / "traj_names.txt" for d in self.split_dirs()]
        for path in candidates:
            if path.is_file():
                return path
        have = self.splits()
        raise DataError(f"no split {split!r} in {self.root}: looked at {', '.join(map(str, candidates))}; "
                        + (f"the splits that exist are {', '.join(map(repr, have))}" if have else
                           "no split exists (write them with `drnwm data split`)"))

    def trajectories(self, split: str | None = None) -> list[str]:
        """Trajectory names: those listed in the split file, or every folder with a traj_data.pkl."""
        if split is not None:
            return read_traj_names(self.split_file(split))
        return sorted(
            p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".") and (p / POSE_FILE).is_file()
        )

    def traj_dir(self, traj: str) -> Path:
        path = self.root / check_traj_name(traj)
        if not path.is_dir():
            raise DataError(f"trajectory {traj!r}: folder {path} does not exist")
        return path

    # ---- poses
    def poses(self, traj: str) -> torch.Tensor:
        """float64 (T, 3) poses (x, y, yaw) in the world frame."""
        if traj not in self._poses:
            path = self.traj_dir(traj) / POSE_FILE
            if not path.is_file():
                raise DataError(f"trajectory {traj!r}: missing {path}")
            poses = read_poses(path, f"trajectory {traj!r} ({path})")  # safe: restricted unpickler
            self._poses[traj] = torch.from_numpy(poses)
        return self._poses[traj]

    def num_frames(self, traj: str) -> int:
        """T; raises DataError when the number of frames and of poses differ."""
        if traj not in self._num_frames:
            n_poses = len(self.poses(traj))
            n_frames = count_frames(self.traj_dir(traj))
            if n_frames != n_poses:
                raise DataError(f"trajectory {traj!r}: {n_frames} frames but {n_poses} poses")
            self._num_frames[traj] = n_poses
        return self._num_frames[traj]

    # ---- frames
    def frame_path(self, traj: str, i: int) -> Path:
        return self.root / check_traj_name(traj) / frame_name(i)

    def frame(self, traj: str, i: int) -> torch.Tensor:
        """float32 (3, H, W) in [-1, 1] after the dataset transform."""
        path = self.frame_path(traj, i)
        if int(i) < 0:
            raise DataError(f"trajectory {traj!r}: frame index {i} is negative")
        try:
            with open_regular(path) as f, Image.open(f) as im:
                im.load()
                img = to_rgb(im, f"trajectory {traj!r}: frame {i} ({path})")
        except FileNotFoundError as e:
            raise DataError(f"trajectory {traj!r}: missing frame {i} ({path})") from e
        except NotRegularFileError as e:
            raise DataError(f"trajectory {traj!r}: frame {i}: {e}") from None
        except Image.DecompressionBombError as e:
            raise DataError(f"trajectory {traj!r}: frame {i} ({path}) is too large to decode ({e})") from None
        except (OSError, SyntaxError, ValueError) as e:  # PIL raises these for corrupt/truncated files
            raise DataError(f"trajectory {traj!r}: cannot decode frame {i} ({path}: {e})") from e
        return transform_image(img, self.config.crop_aspect, self.config.image_size)

    def frames(self, traj: str, idx: Sequence[int] | torch.Tensor) -> torch.Tensor:
        """(n, 3, H, W) frames at the given indices."""
        idx = idx.tolist() if isinstance(idx, torch.Tensor) else list(idx)
        if not idx:
            s = self.config.image_size
            return torch.empty(0, 3, s, s)
        return torch.stack([self.frame(traj, i) for i in idx])

    def transform_config(self) -> dict:
        """What determines the pixels frame() returns (part of latent-cache keys)."""
        return {"crop_aspect": self.config.crop_aspect, "image_size": self.config.image_size}

    def __repr__(self) -> str:
        return f"GNMDataset({str(self.root)!r}, name={self.config.name!r}, image_size={self.config.image_size})"
