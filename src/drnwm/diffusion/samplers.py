"""Samplers on diffusers schedulers (schedulers live apart from the models).

- "ddpm": ancestral DDPM respaced to N steps with the learned-range variance (NWM's eval uses 250),
  diffusers DDPMScheduler(variance_type="learned_range") over IDDPM's exact kept timesteps (passed
  as custom timesteps, so the respaced betas are IDDPM's; checked in tests/test_diffusion.py).
- "ddim": deterministic DDIM (eta = 0) on eps, "trailing" spacing (starts at t = 999), for speed.

`model_fn(x_t, t)` gets x_t of the noise's shape (B, ..., C, H, W) and t (B,) long on the original
1000-step scale, and returns (B, ..., 2C, H, W). No clipping of x0 by default (SD-VAE latents are
unbounded, and NWM's evaluation does not clip); `clip_x0=b` clips the x0 estimate to [-b, b] at
every step, for tokenizers whose latents are bounded (the pixel tokenizer: b = 1).
"""

from __future__ import annotations

import numbers
from typing import Callable, Sequence

import torch
from tqdm.auto import tqdm

from drnwm.diffusion.gaussian import linear_beta_range, space_timesteps
from drnwm.errors import ConfigError

ModelFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


_PREDICTION_TYPES = {"eps": "epsilon", "x0": "sample", "v": "v_prediction"}  # ours -> diffusers'


def _scheduler_kwargs(num_train_timesteps: int, clip_x0: float | None = None, prediction: str = "eps") -> dict:
    clip = {"clip_sample": True, "clip_sample_range": float(clip_x0)} if clip_x0 else {"clip_sample": False}
    if prediction not in _PREDICTION_TYPES:
        raise ConfigError(f"unknown prediction {prediction!r}; known: {sorted(_PREDICTION_TYPES)}")
    beta_start, beta_end = linear_beta_range(num_train_timesteps)  # the training schedule's
    return dict(num_train_timesteps=num_train_timesteps, beta_start=beta_start, beta_end=beta_end,
                beta_schedule="linear", prediction_type=_PREDICTION_TYPES[prediction], **clip)


def check_steps(steps, num_train_timesteps: int = 1000) -> int:
    """`steps` as an int if it is a whole number of sampler steps in 1 .. num_train_timesteps;
    ConfigError otherwise. Zero or negative steps would leave the reverse process empty (the
    "prediction" is the initial noise, the model never called) or divide by zero; more steps than
    the diffusion has timesteps cannot be respaced."""
    ok = isinstance(steps, numbers.Integral) and not isinstance(steps, bool)
    if not ok and isinstance(steps, float) and steps.is_integer():
        ok, steps = True, int(steps)
    if not ok or not 1 <= int(steps) <= int(num_train_timesteps):
        raise ConfigError(f"sampler steps (--steps, steps=) must be a whole number from 1 to "
                          f"{int(num_train_timesteps)} (the diffusion's timesteps), got {steps!r}")
    return int(steps)


class Sampler:
    """Runs a diffusers scheduler's reverse process with a model callable."""

    def __init__(self, kind: str = "ddpm", steps: int = 250, num_train_timesteps: int = 1000,
                 clip_x0: float | None = None, prediction: str = "eps"):
        # lazy: importing diffusers takes seconds (it loads much of its package), and training code
        # imports drnwm.diffusion for GaussianDiffusion alone
        from diffusers import DDIMScheduler, DDPMScheduler

        steps = check_steps(steps, num_train_timesteps)
        self.kind, self.steps, self.num_train_timesteps, self.clip_x0 = kind, steps, num_train_timesteps, clip_x0
        self.prediction = prediction
        kwargs = _scheduler_kwargs(num_train_timesteps, clip_x0, prediction)
        if kind == "ddpm":
            # eps models carry the learned-range variance (NWM); x0 / v models have none
            variance = "learned_range" if prediction == "eps" else "fixed_small"
            self.scheduler = DDPMScheduler(variance_type=variance, **kwargs)
            self.scheduler.set_timesteps(timesteps=space_timesteps(num_train_timesteps, steps)[::-1])
        elif kind == "ddim":
            self.scheduler = DDIMScheduler(set_alpha_to_one=True, timestep_spacing="trailing", **kwargs)
            self.scheduler.set_timesteps(steps)
        else:
            raise ConfigError(f"unknown sampler {kind!r}; use 'ddpm' or 'ddim'")

    @property
    def timesteps(self) -> list[int]:
        return [int(t) for t in self.scheduler.timesteps]

    @torch.no_grad()
    def sample(self, model_fn: ModelFn, noise: torch.Tensor,
               generator: torch.Generator | Sequence[torch.Generator] | None = None,
               progress: bool = False) -> torch.Tensor:
        """noise (B, ..., C, H, W) -> x0 of the same shape.

        generator: DDPM's step noise (DDIM draws none). One generator is shared by the batch, so a
        sample's noise depends on the batch it is drawn in; a sequence of B generators gives each
        sample its own, so a result depends only on its own generator, whatever the batch size, the
        batch's other samples or the number of processes sharing the work.
        """
        x = noise
        B, C, H, W = x.shape[0], *x.shape[-3:]
        per_sample = isinstance(generator, (list, tuple))
        if per_sample and len(generator) != B:
            raise ValueError(f"{len(generator)} generators for a batch of {B} samples: give one per sample")
        for t in tqdm(self.timesteps, disable=not progress, desc=f"{self.kind} {self.steps}", leave=False):
            t_batch = torch.full((B,), t, dtype=torch.long, device=x.device)
            out = model_fn(x, t_batch)
            flat_x = x.reshape(-1, C, H, W)  # the scheduler splits eps/variance on dim 1
            flat_out = out.reshape(-1, out.shape[-3], H, W)
            if self.kind == "ddpm":
                step_out = flat_out if self.prediction == "eps" else flat_out[:, :C]
                if per_sample:  # DDPM's step is stateless: one call per sample, on its own rows
                    r = flat_x.shape[0] // B
                    x = torch.cat([self.scheduler.step(step_out[i * r:(i + 1) * r], t, flat_x[i * r:(i + 1) * r],
                                                       generator=g).prev_sample for i, g in enumerate(generator)])
                else:
                    x = self.scheduler.step(step_out, t, flat_x, generator=generator).prev_sample
            else:
                x = self.scheduler.step(flat_out[:, :C], t, flat_x, eta=0.0).prev_sample
            x = x.reshape(noise.shape)
        return x


def make_sampler(kind: str = "ddpm", steps: int = 250, num_train_timesteps: int = 1000,
                 clip_x0: float | None = None, prediction: str = "eps") -> Sampler:
    return Sampler(kind, steps, num_train_timesteps, clip_x0, prediction)
