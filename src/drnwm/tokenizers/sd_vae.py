"""Stable Diffusion's VAE (sd-vae-ft-ema) through diffusers' AutoencoderKL, latents scaled by 0.18215.

Weights load only from a local folder (no hub access at run time); a missing folder is a
MissingWeightsError saying how to provide it. `from_config` builds a small random VAE for tests.
"""

from __future__ import annotations

from pathlib import Path

import torch

from drnwm.tokenizers.base import Tokenizer, load_autoencoder_kl

SD_VAE_SCALE = 0.18215
_HOW_TO = ("download the diffusers folder of 'stabilityai/sd-vae-ft-ema' (config.json + "
           "diffusion_pytorch_model.safetensors) on a machine with network access, e.g. "
           "`huggingface-cli download stabilityai/sd-vae-ft-ema --local-dir DIR`, copy it here and "
           "pass its path as the tokenizer's 'path'")


class SDVAETokenizer(Tokenizer):
    name = "sd-vae"

    def __init__(self, path: str | Path | None = None, device: str | torch.device | None = None,
                 dtype: torch.dtype | None = None, vae=None):
        self.path = None if path is None else str(path)
        if vae is None:
            vae = load_autoencoder_kl(path, "SD-VAE weights", _HOW_TO)
        self.vae = vae.eval().requires_grad_(False)
        if device is not None or dtype is not None:
            self.vae.to(device=device, dtype=dtype)
        self._factor = 2 ** (len(self.vae.config.block_out_channels) - 1)

    @classmethod
    def from_config(cls, config: dict | None = None) -> "SDVAETokenizer":
        """A randomly initialised AutoencoderKL from a (small) diffusers config, for tests."""
        # lazy: importing diffusers takes seconds; the pixel tokenizer never needs it
        from diffusers import AutoencoderKL

        config = config or dict(block_out_channels=(8, 8), down_block_types=("DownEncoderBlock2D",) * 2,
                                up_block_types=("UpDecoderBlock2D",) * 2, latent_channels=4,
                                layers_per_block=1, norm_num_groups=4, sample_size=32)
        return cls(vae=AutoencoderKL(**config))

    @property
    def _param(self):
        return next(self.vae.parameters())

    @torch.no_grad()
    def encode(self, images, sample=False, generator=None):
        """(B, 3, H, W) in [-1, 1] -> (B, 4, H/8, W/8) (sd-vae-ft-ema): a sample of the latent
        distribution (training, NWM) when sample=True, else its mean."""
        p = self._param
        dist = self.vae.encode(images.to(p.device, p.dtype)).latent_dist
        z = dist.sample(generator=generator) if sample else dist.mean
        return (z * SD_VAE_SCALE).float()

    @torch.no_grad()
    def decode(self, latents):
        p = self._param
        return self.vae.decode(latents.to(p.device, p.dtype) / SD_VAE_SCALE).sample.float().clamp(-1, 1)

    def latent_shape(self, image_size):
        H, W = self._hw(image_size)
        return (int(self.vae.config.latent_channels), H // self._factor, W // self._factor)

    def config(self):
        return {"name": "sd-vae", "path": self.path, "scale": SD_VAE_SCALE}
