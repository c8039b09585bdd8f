"""The matcher interface and image conversion shared by all matchers."""

from __future__ import annotations

from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from drnwm.utils.images import to_uint8_tensor

# A filter sees both images (uint8 H x W x 3) and the matches and returns a keep-mask (M,) bool.
MatchFilter = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def to_uint8_image(img) -> np.ndarray:
    """uint8 (H, W, 3) numpy, or a float tensor/array (3, H, W) in [-1, 1] -> uint8 (H, W, 3)."""
    if isinstance(img, torch.Tensor):
        img = img.detach().cpu()
        img = (img if img.dtype == torch.uint8 else to_uint8_tensor(img)).numpy()
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.transpose(img, (1, 2, 0))
    if img.dtype != np.uint8:
        img = to_uint8_tensor(torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32))).numpy()
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected an image (H, W, 3) uint8 or (3, H, W) float, got shape {img.shape}")
    return np.ascontiguousarray(img)


def no_matches() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The empty result of `Matcher._match_raw`: kpts_a (0, 2), kpts_b (0, 2), confidence (0,)."""
    return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32)


def upscaled_gray(img: np.ndarray, scale: float) -> np.ndarray:
    """uint8 (H, W, 3) RGB -> uint8 grey, enlarged `scale` times (bicubic) when scale != 1."""
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return g if scale == 1 else cv2.resize(g, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)


class Matcher:
    """`match(img_a, img_b) -> (kpts_a (M, 2), kpts_b (M, 2), confidence (M,))`, float32 tensors.

    Keypoints are pixels (u, v) with pixel centres at integers. Subclasses implement `_match_raw` on
    uint8 (H, W, 3) images; the filters (each returning a keep-mask) run afterwards, in order.
    """

    name = "matcher"

    def __init__(self, filters: Sequence[MatchFilter] = ()):
        self.filters = list(filters)

    def _match_raw(self, img_a: np.ndarray, img_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def match(self, img_a, img_b) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        a, b = to_uint8_image(img_a), to_uint8_image(img_b)
        ka, kb, conf = self._match_raw(a, b)
        ka = np.asarray(ka, np.float32).reshape(-1, 2)
        kb = np.asarray(kb, np.float32).reshape(-1, 2)
        conf = np.asarray(conf, np.float32).reshape(-1)
        for f in self.filters:
            if len(ka) == 0:
                break
            keep = np.asarray(f(a, b, ka, kb, conf), bool).reshape(-1)
            ka, kb, conf = ka[keep], kb[keep], conf[keep]
        return torch.from_numpy(ka.copy()), torch.from_numpy(kb.copy()), torch.from_numpy(conf.copy())

    def spec(self) -> dict:
        """Plain-data description (for cache keys and for rebuilding in worker processes)."""
        return {"name": self.name}

    __call__ = match

