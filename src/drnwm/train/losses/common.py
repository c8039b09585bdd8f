"""What both recipes' losses share: images to latents, and each sample's seeded noise and timesteps.

Noise and timesteps of sample b come from (train.seed, sample_key[b]) (sampler.per_sample_*), so a
sample gets the same draw whichever rank, batch or resume it lands in.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from drnwm.train.sampler import per_sample_randint, per_sample_randn

# salts of the per-sample streams (data.mixture's anchor-or-chunk draw uses 4)
SALT_T, SALT_NOISE, SALT_VAE = 1, 2, 3
SALT_PREVIEW = 99  # the preview's fixed noise


class Frozen:
    """Holds a module outside nn.Module registration (the tokenizer: no grads, not in DDP)."""

    def __init__(self, obj):
        self.obj = obj


class LatentStep(nn.Module):
    """A recipe's loss module: `model` (the network being trained), `diffusion`, the frozen tokenizer,
    and how batches hold frames (`is_latent`: a latent cache's latents, else images to encode)."""

    def __init__(self, model, diffusion, tokenizer, seed: int, sample_latents: bool, is_latent: bool):
        super().__init__()
        self.model, self.diffusion, self._tok = model, diffusion, Frozen(tokenizer)
        self.seed, self.sample_latents, self.is_latent = seed, sample_latents, is_latent

    def to_latents(self, frames: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """(B, n, 3, H, W) images -> (B, n, C, h, w) latents (identity when the batch holds latents)."""
        if self.is_latent:
            return frames
        tok = self._tok.obj
        B, n = frames.shape[:2]
        gen = None
        if self.sample_latents:
            gen = torch.Generator(device=frames.device).manual_seed(int(keys[0]) * 7919 + self.seed + SALT_VAE)
        with torch.no_grad():
            z = tok.encode(frames.flatten(0, 1), sample=self.sample_latents, generator=gen)
        return z.unflatten(0, (B, n)).float()

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self._tok.obj.decode(z)


def noise_and_t(keys: torch.Tensor, x0: torch.Tensor, seed: int, num_timesteps: int, per_frame: bool):
    """Per-sample seeded noise (like x0) and timesteps: (B,) or (B, G) when per_frame."""
    shape = tuple(x0.shape[1:])
    noise = per_sample_randn(keys.cpu(), shape, seed, SALT_NOISE).to(x0.device, x0.dtype)
    if per_frame:
        G = x0.shape[1]
        t = torch.stack([per_sample_randint(keys.cpu(), num_timesteps, seed, SALT_T + 10 * g) for g in range(G)], 1)
    else:
        t = per_sample_randint(keys.cpu(), num_timesteps, seed, SALT_T)
    return noise, t.to(x0.device)


def preview_noise(keys: torch.Tensor, x0: torch.Tensor, seed: int) -> torch.Tensor:
    """The preview's fixed per-sample noise, like x0 (B, ...)."""
    return per_sample_randn(keys.cpu(), tuple(x0.shape[1:]), seed, SALT_PREVIEW).to(x0)
