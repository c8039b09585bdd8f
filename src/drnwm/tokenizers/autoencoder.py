"""A small diffusers AutoencoderKL trained on the data itself: SD-VAE's role at CPU scale.

At 64 px the pixel tokenizer hands the transformer 8 x 8-pixel patches whose detail it cannot
predict, and the model's per-token linear decoder turns its uncertainty into a tile mosaic. A
convolutional autoencoder (64 px -> 8 x 16 x 16) gives compact latents whose decoder shares
detail across token borders. The folder is a diffusers `save_pretrained` folder plus
`tokenizer.json`; the config's `scaling_factor` / `shift_factor` normalise the latents to about
unit variance (measured on the training frames by `drnwm.tokenizers.train.train_autoencoder`), as
SD's 0.18215 does for SD-VAE.

For speed on a CPU the AutoencoderKL works on 2 x 2 space-to-depth frames (12 x 32 x 32 at 64 px,
`space_to_depth` in tokenizer.json): full-resolution convolutions made diffusers' 64 px
AutoencoderKL several times slower to train here (`benchmarks/run.py autoencoder`).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F

from drnwm.errors import MissingWeightsError
from drnwm.tokenizers.base import Tokenizer, load_autoencoder_kl

_HOW_TO = "train one with `drnwm tokenizer train --data DATASET --out FOLDER`"


def small_autoencoder_config(latent_channels: int = 8, widths: tuple[int, ...] = (32, 64), space_to_depth: int = 2,
                             image_size: int = 64) -> dict:
    """AutoencoderKL config on s x s space-to-depth frames: len(widths) - 1 halvings after the
    space-to-depth s, so 64 px -> 16 x 16 latents with the defaults."""
    s = int(space_to_depth)
    return dict(in_channels=3 * s * s, out_channels=3 * s * s, down_block_types=("DownEncoderBlock2D",) * len(widths),
                up_block_types=("UpDecoderBlock2D",) * len(widths), block_out_channels=tuple(widths),
                layers_per_block=1, latent_channels=latent_channels, norm_num_groups=16,
                sample_size=image_size // s, scaling_factor=1.0, shift_factor=0.0, force_upcast=False)


class AutoencoderTokenizer(Tokenizer):
    name = "autoencoder"

    def __init__(self, path: str | Path | None = None, vae=None, space_to_depth: int | None = None, device=None):
        self.path = None if path is None else str(path)
        if space_to_depth is None and path is not None and (Path(path) / "tokenizer.json").is_file():
            space_to_depth = json.loads((Path(path) / "tokenizer.json").read_text()).get("space_to_depth", 1)
        self.space_to_depth = int(space_to_depth or 1)
        if vae is None:
            vae = load_autoencoder_kl(path, "autoencoder tokenizer", _HOW_TO, errors=(OSError, ValueError))
        self.vae = vae.eval().requires_grad_(False)
        if device is not None:
            self.vae.to(device)
        self._factor = self.space_to_depth * 2 ** (len(self.vae.config.block_out_channels) - 1)
        if int(self.vae.config.in_channels) != 3 * self.space_to_depth ** 2:
            raise MissingWeightsError(f"autoencoder in {path}: in_channels {self.vae.config.in_channels} does not fit "
                                      f"space_to_depth {self.space_to_depth} of RGB frames (tokenizer.json)")

    @property
    def scale(self) -> float:
        return float(self.vae.config.scaling_factor)

    @property
    def shift(self) -> float:
        return float(self.vae.config.shift_factor or 0.0)

    @property
    def _param(self):
        return next(self.vae.parameters())

    @torch.no_grad()
    def encode(self, images, sample=False, generator=None):
        """(B, 3, H, W) in [-1, 1] -> (B, C, H/f, W/f), (z - shift) * scale; the posterior mean
        unless sample=True."""
        p = self._param
        if images.shape[-1] % self._factor or images.shape[-2] % self._factor:
            raise ValueError(f"image size {tuple(images.shape[-2:])} is not divisible by the autoencoder's factor {self._factor}")
        x = images.to(p.device, p.dtype)
        if self.space_to_depth > 1:
            x = F.pixel_unshuffle(x, self.space_to_depth)
        dist = self.vae.encode(x).latent_dist
        z = dist.sample(generator=generator) if sample else dist.mean
        return ((z - self.shift) * self.scale).float()

    @torch.no_grad()
    def decode(self, latents):
        p = self._param
        z = latents.to(p.device, p.dtype) / self.scale + self.shift
        y = self.vae.decode(z).sample.float()
        if self.space_to_depth > 1:
            y = F.pixel_shuffle(y, self.space_to_depth)
        return y.clamp(-1, 1)

    def latent_shape(self, image_size):
        H, W = self._hw(image_size)
        return (int(self.vae.config.latent_channels), H // self._factor, W // self._factor)

    def config(self):
        return {"name": "autoencoder", "path": self.path}
