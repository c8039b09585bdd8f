"""Frames in the forms people hold them -> the package's convention, and back.

The package's convention (docs/conventions.md): float tensors (..., 3, H, W) in [-1, 1]. People
hold frames as uint8 (H, W, 3) numpy arrays (imageio, OpenCV after BGR->RGB), PIL images, or
already-converted tensors. `as_images` accepts any of these (one frame or a sequence / batch) and
`to_uint8` returns uint8 (..., H, W, 3) numpy arrays.

The package's one [-1, 1] <-> uint8 conversion (frames written to disk, matchers, tokenizer data):
    to uint8:   round((clamp(x, -1, 1) + 1) * 127.5), in float32, round half to even
    from uint8: v / 127.5 - 1, in float32
`to_uint8_tensor` / `from_uint8_tensor` keep the layout and device (channels wherever they are);
`to_uint8` / `from_uint8` also move the channels: (..., 3, H, W) tensor <-> (..., H, W, 3) numpy.
A uint8 frame survives the round trip exactly.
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
            return from_uint8(t)
        if t.ndim < 3 or t.shape[-3] != 3:
            raise ConfigError(f"a float image tensor must be (..., 3, H, W) in [-1, 1], got shape {tuple(t.shape)}")
        t = t.float()
        if t.numel() and (float(t.min()) < -1.001 or float(t.max()) > 1.001):
            raise ConfigError(f"a float image tensor must hold values in [-1, 1], got [{float(t.min()):.3g}, "
                              f"{float(t.max()):.3g}] (pass uint8 arrays for 0..255 images)")
        return t
    if isinstance(x, Image.Image):
        return from_uint8(np.asarray(x.convert("RGB")))
    a = np.asarray(x)
    if a.dtype == object:
        return torch.stack([_one(v) for v in x])
    if a.dtype != np.uint8:
        raise ConfigError(f"numpy frames must be uint8 (H, W, 3) RGB arrays, got dtype {a.dtype} "
                          "(float frames: pass a torch tensor (3, H, W) in [-1, 1])")
    return from_uint8(a)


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


def to_uint8_tensor(images: torch.Tensor) -> torch.Tensor:
    """Float images in [-1, 1], any shape -> uint8 tensor of the same shape and device.

    Values outside [-1, 1] are clamped (a model's output overshoots a little); NaN has no uint8
    value (the cast is unspecified), so callers that must notice NaN check before converting."""
    return ((images.detach().float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)


def from_uint8_tensor(images: torch.Tensor) -> torch.Tensor:
    """uint8 tensor, any shape -> float32 in [-1, 1] of the same shape and device."""
    if images.dtype != torch.uint8:
        raise ConfigError(f"expected a uint8 tensor, got {images.dtype}")
    return images.float() / 127.5 - 1.0


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(..., 3, H, W) float in [-1, 1] -> (..., H, W, 3) uint8 numpy (on the CPU)."""
    return to_uint8_tensor(images.detach().cpu()).movedim(-3, -1).numpy()


def from_uint8(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(..., H, W, 3) uint8 RGB (numpy or tensor) -> (..., 3, H, W) float32 in [-1, 1], contiguous,
    never sharing memory with `frames`."""
    # a copy: torch.from_numpy refuses read-only arrays (np.asarray of a PIL image) and negative strides
    t = frames if isinstance(frames, torch.Tensor) else torch.from_numpy(np.array(frames, copy=True))
    if t.ndim < 3 or t.shape[-1] != 3:
        raise ConfigError(f"uint8 frames must be (..., H, W, 3) RGB, got shape {tuple(t.shape)}")
    return from_uint8_tensor(t).movedim(-1, -3).contiguous()
