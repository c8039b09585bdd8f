"""NWM's Gaussian diffusion (schedule, eps + VB loss) and samplers over diffusers schedulers."""

from drnwm.diffusion.gaussian import GaussianDiffusion, linear_betas, space_timesteps
from drnwm.diffusion.samplers import Sampler, make_sampler

__all__ = ["GaussianDiffusion", "Sampler", "linear_betas", "make_sampler", "space_timesteps"]
