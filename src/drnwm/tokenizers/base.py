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


def quiet_from_pretrained(cls, folder):
    """cls.from_pretrained(folder) from local files, without diffusers' "install accelerate"
    warning: noise for a user, and its handler may write to a stream that is gone (a closed
    capture stream under pytest), which printed a traceback into a one-line error."""
    # lazy: importing diffusers takes seconds; only the VAE tokenizers load with it
    from diffusers.utils import logging as diffusers_logging

    level = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()
    try:
        return cls.from_pretrained(str(folder), local_files_only=True)
    finally:
        diffusers_logging.set_verbosity(level)
