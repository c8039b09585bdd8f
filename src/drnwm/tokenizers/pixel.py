"""Pixel tokenizer: the image is the latent, optionally space-to-depth (tiny CPU models, tests)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from drnwm.errors import ConfigError
from drnwm.tokenizers.base import Tokenizer


class PixelTokenizer(Tokenizer):
    name = "pixel"
    latent_bound = 1.0  # the latents are the pixels, in [-1, 1]

    def __init__(self, space_to_depth: int = 1):
        if int(space_to_depth) < 1:
            raise ConfigError(f"space_to_depth must be >= 1, got {space_to_depth}")
        self.space_to_depth = int(space_to_depth)

    def encode(self, images, sample=False, generator=None):
        """(B, 3, H, W) -> (B, 3 s^2, H/s, W/s); deterministic (`sample` is ignored)."""
        s = self.space_to_depth
        if images.shape[-1] % s or images.shape[-2] % s:
            raise ValueError(f"image size {tuple(images.shape[-2:])} is not divisible by space_to_depth {s}")
        return F.pixel_unshuffle(images, s) if s > 1 else images

    def decode(self, latents):
        s = self.space_to_depth
        out = F.pixel_shuffle(latents, s) if s > 1 else latents
        return out.clamp(-1, 1)

    def latent_shape(self, image_size):
        H, W = self._hw(image_size)
        s = self.space_to_depth
        return (3 * s * s, H // s, W // s)

    def config(self):
        return {"name": "pixel", "space_to_depth": self.space_to_depth}
