"""Match filters (the paper rejects low-confidence matches and matches on sky, dynamic objects and
invalid fisheye borders). Each filter is a callable
`(img_a, img_b, kpts_a (M, 2), kpts_b (M, 2), confidence (M,)) -> keep (M,) bool`."""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np


def _sample(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Nearest-pixel lookup of an (H, W) mask at (u, v) points; outside the image -> False."""
    H, W = mask.shape
    u = np.round(pts[:, 0]).astype(int)
    v = np.round(pts[:, 1]).astype(int)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = np.zeros(len(pts), bool)
    out[inside] = mask[v[inside], u[inside]]
    return out


class ConfidenceFilter:
    """Keep matches with confidence >= `threshold` (the paper: LoFTR confidence > 0.8)."""

    def __init__(self, threshold: float = 0.8):
        self.threshold = threshold

    def __call__(self, img_a, img_b, ka, kb, conf):
        return conf >= self.threshold


class BorderFilter:
    """Drop matches on or next to dark invalid pixels (black fisheye borders, padding).

    A pixel is invalid when its max channel is <= `dark_threshold`; the invalid area is dilated by
    `margin` pixels, and points within `margin` of the image edge are dropped too.
    """

    def __init__(self, dark_threshold: int = 8, margin: int = 3):
        self.dark_threshold, self.margin = dark_threshold, margin

    def valid_mask(self, img: np.ndarray) -> np.ndarray:
        dark = (img.max(-1) <= self.dark_threshold).astype(np.uint8)
        if self.margin > 0:
            k = np.ones((2 * self.margin + 1, 2 * self.margin + 1), np.uint8)
            dark = cv2.dilate(dark, k)
            dark[: self.margin], dark[-self.margin:] = 1, 1
            dark[:, : self.margin], dark[:, -self.margin:] = 1, 1
        return dark == 0

    def __call__(self, img_a, img_b, ka, kb, conf):
        return _sample(self.valid_mask(img_a), ka) & _sample(self.valid_mask(img_b), kb)


class SkyFilter:
    """Colour heuristic for sky/cloud: bright, and either low-saturation (cloud, overcast) or blue
    hue, in the upper `upper_fraction` of the image. Cheap and crude; off by default."""

    def __init__(self, upper_fraction: float = 0.6, min_value: int = 150, max_saturation: int = 50,
                 blue_hue: tuple[int, int] = (90, 130), min_blue_saturation: int = 60):
        self.upper_fraction, self.min_value, self.max_saturation = upper_fraction, min_value, max_saturation
        self.blue_hue, self.min_blue_saturation = blue_hue, min_blue_saturation

    def sky_mask(self, img: np.ndarray) -> np.ndarray:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # OpenCV hue in [0, 180)
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        bright = v >= self.min_value
        grey = s <= self.max_saturation
        blue = (h >= self.blue_hue[0]) & (h <= self.blue_hue[1]) & (s >= self.min_blue_saturation)
        sky = bright & (grey | blue)
        sky[int(round(self.upper_fraction * img.shape[0])):] = False
        return sky

    def __call__(self, img_a, img_b, ka, kb, conf):
        return ~_sample(self.sky_mask(img_a), ka) & ~_sample(self.sky_mask(img_b), kb)


class SemanticFilter:
    """Hook for a semantic model (dynamic objects, sky): `keep_fn(img uint8 (H, W, 3)) -> (H, W)
    bool` with True where matches may be kept; applied to both images."""

    def __init__(self, keep_fn: Callable[[np.ndarray], np.ndarray]):
        self.keep_fn = keep_fn

    def __call__(self, img_a, img_b, ka, kb, conf):
        keep_a = np.asarray(self.keep_fn(img_a), bool)
        keep_b = np.asarray(self.keep_fn(img_b), bool)
        return _sample(keep_a, ka) & _sample(keep_b, kb)
