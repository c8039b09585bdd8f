"""Frames in the forms people hold them -> the package's convention, and back.

The package's convention (docs/conventions.md): float tensors (..., 3, H, W) in [-1, 1]. People
hold frames as uint8 (H, W, 3) numpy arrays (imageio, OpenCV after BGR->RGB), PIL images, or
already-converted tensors. `as_images` accepts any of these (one frame or a sequence / batch) and
`to_uint8` returns uint8 (..., H, W, 3) numpy arrays.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from PIL import Image

from drnwm.errors import ConfigError


def _one(x: Any) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu()
        if t.dtype == torch.uint8:
            return _from_uint8(t.numpy())
        if t.ndim < 3 or t.shape[-3] != 3:
            raise ConfigError(f"a float image tensor must be (..., 3, H, W) in [-1, 1], got shape {tuple(t.shape)}")
        t = t.float()
        if t.numel() and (float(t.min()) < -1.001 or float(t.max()) > 1.001):
            raise ConfigError(f"a float image tensor must hold values in [-1, 1], got [{float(t.min()):.3g}, "
                              f"{float(t.max()):.3g}] (pass uint8 arrays for 0..255 images)")
        return t
    if isinstance(x, Image.Image):
        return _from_uint8(np.asarray(x.convert("RGB")))
    a = np.asarray(x)
    if a.dtype == object:
        return torch.stack([_one(v) for v in x])
    if a.dtype != np.uint8:
        raise ConfigError(f"numpy frames must be uint8 (H, W, 3) RGB arrays, got dtype {a.dtype} "
                          "(float frames: pass a torch tensor (3, H, W) in [-1, 1])")
    return _from_uint8(a)


def _from_uint8(a: np.ndarray) -> torch.Tensor:
    if a.ndim < 3 or a.shape[-1] != 3:
        raise ConfigError(f"uint8 frames must be (..., H, W, 3) RGB, got shape {a.shape}")
    return (torch.from_numpy(np.array(a, copy=True)).float() / 127.5 - 1.0).movedim(-1, -3).contiguous()


def as_images(frames: Any) -> torch.Tensor:
    """One frame -> (3, H, W); a list / batch of frames -> (N, 3, H, W); float32 in [-1, 1]."""
    if isinstance(frames, (list, tuple)):
        if not frames:
            raise ConfigError("no frames given")
        parts = [_one(f) for f in frames]
        shapes = {tuple(p.shape) for p in parts}
        if len(shapes) > 1:
            raise ConfigError(f"frames of different sizes: {sorted(shapes)}")
        return torch.stack(parts)
    return _one(frames)


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(..., 3, H, W) in [-1, 1] -> (..., H, W, 3) uint8 numpy."""
    return ((images.detach().float().cpu().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).movedim(-3, -1).numpy()
