"""The tokenizer interface the data layer's latent cache, the trainer and the rollouts use."""

from __future__ import annotations

import torch


class Tokenizer:
    """encode: images (B, 3, H, W) in [-1, 1] -> latents (B, C, h, w); decode: the inverse,
    clipped to [-1, 1]."""

    name: str = "base"
    # Bound on |latent| known a priori (None = unbounded, as SD-VAE latents). Samplers clip their
    # x0 estimate to it: harmless for a good model, and it stops an under-trained one from
    # diverging to values no image can have.
    latent_bound: float | None = None

    def encode(self, images: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def latent_shape(self, image_size: tuple[int, int] | int) -> tuple[int, int, int]:
        """(C, h, w) of the latent of an image of (H, W)."""
        raise NotImplementedError

    def config(self) -> dict:
        """Plain data that `build_tokenizer` turns back into this tokenizer."""
        raise NotImplementedError

    @staticmethod
    def _hw(image_size) -> tuple[int, int]:
        return (image_size, image_size) if isinstance(image_size, int) else (int(image_size[0]), int(image_size[1]))
