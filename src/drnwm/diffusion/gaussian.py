"""NWM's diffusion process (IDDPM / DiT): 1000 steps, linear betas 1e-4..0.02, epsilon prediction
with learned-range variance, loss = MSE(eps) + variational bound.

Hand-written (diffusers has no training loss with a learned variance): the VB term is the KL
between the true posterior q(x_{t-1} | x_t, x_0) and the model's Gaussian, in bits per dimension,
with the model mean detached so the VB only trains the variance (IDDPM's hybrid loss), and the
discretised-Gaussian decoder NLL at t = 0. The channel axis is dim -3, so (B, C, H, W) and
(B, K, C, H, W) both work; every loss is averaged over all non-batch dims -> (B,).
"""

from __future__ import annotations

import math
from typing import Callable

import torch


# NWM's (IDDPM's) beta schedule, defined here once: linear from BETA_START to BETA_END over 1000
# steps, the endpoints scaled by 1000 / T for T steps. The samplers give diffusers the same
# endpoints (`linear_beta_range`; its "linear" schedule is their float32 linspace).
BETA_START, BETA_END = 1e-4, 0.02


def linear_beta_range(num_timesteps: int = 1000, start: float = BETA_START,
                      end: float = BETA_END) -> tuple[float, float]:
    """The first and last beta for `num_timesteps` steps (IDDPM's scaling; exactly start, end at 1000)."""
    scale = 1000 / num_timesteps
    return scale * start, scale * end


def linear_betas(num_timesteps: int = 1000, start: float = BETA_START, end: float = BETA_END) -> torch.Tensor:
    """(T,) float64, linear between `linear_beta_range`'s endpoints."""
    first, last = linear_beta_range(num_timesteps, start, end)
    return torch.linspace(first, last, num_timesteps, dtype=torch.float64)


def space_timesteps(num_timesteps: int, steps: int) -> list[int]:
    """IDDPM's respacing for one section: `steps` evenly strided steps, always 0 and T-1."""
    if steps > num_timesteps or steps < 1:
        raise ValueError(f"cannot respace {num_timesteps} steps to {steps}")
    if steps == 1:
        return [0]
    stride = (num_timesteps - 1) / (steps - 1)
    taken, cur = [], 0.0
    for _ in range(steps):
        taken.append(round(cur))
        cur += stride
    return sorted(set(taken))


def mean_flat(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(1).mean(dim=1)


def normal_kl(mean1, logvar1, mean2, logvar2):
    """KL(N(mean1, e^logvar1) || N(mean2, e^logvar2)) elementwise."""
    return 0.5 * (-1.0 + logvar2 - logvar1 + torch.exp(logvar1 - logvar2) + (mean1 - mean2) ** 2 * torch.exp(-logvar2))


def _approx_std_normal_cdf(x):
    return 0.5 * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def discretized_gaussian_log_likelihood(x, means, log_scales):
    """log p(x) of data in [-1, 1] quantised to 256 bins under N(means, e^(2 log_scales))."""
    centered = x - means
    inv_stdv = torch.exp(-log_scales)
    cdf_plus = _approx_std_normal_cdf(inv_stdv * (centered + 1.0 / 255.0))
    cdf_min = _approx_std_normal_cdf(inv_stdv * (centered - 1.0 / 255.0))
    log_cdf_plus = torch.log(cdf_plus.clamp(min=1e-12))
    log_one_minus_cdf_min = torch.log((1.0 - cdf_min).clamp(min=1e-12))
    cdf_delta = cdf_plus - cdf_min
    return torch.where(x < -0.999, log_cdf_plus,
                       torch.where(x > 0.999, log_one_minus_cdf_min, torch.log(cdf_delta.clamp(min=1e-12))))


PREDICTIONS = ("eps", "x0", "v")
LOSS_WEIGHTINGS = ("none", "min_snr")


class GaussianDiffusion:
    """Schedule tensors are float64 on the CPU; `_extract` moves/casts the needed entries.

    prediction: what the network's first C output channels are. "eps" (NWM: with learned-range
    variance in the next C channels, hybrid loss) or, for models without learned sigma, "x0" (the
    clean latent: pixel-space transformers denoise well when they predict the image, JiT 2025) or
    "v" (sqrt(acp) eps - sqrt(1 - acp) x0). loss_weighting for "x0" / "v": "none" (plain MSE on the
    predicted quantity; for x0 this weights the high-noise steps that decide the layout far more
    than the eps loss does) or "min_snr" (Min-SNR-5, Hang et al. 2023, expressed for that target).
    """

    def __init__(self, num_timesteps: int = 1000, beta_start: float = BETA_START, beta_end: float = BETA_END,
                 prediction: str = "eps", loss_weighting: str = "none", min_snr_gamma: float = 5.0):
        if prediction not in PREDICTIONS:
            raise ValueError(f"unknown prediction {prediction!r}; known: {list(PREDICTIONS)}")
        if loss_weighting not in LOSS_WEIGHTINGS:
            raise ValueError(f"unknown loss_weighting {loss_weighting!r}; known: {list(LOSS_WEIGHTINGS)}")
        self.prediction, self.loss_weighting, self.min_snr_gamma = prediction, loss_weighting, float(min_snr_gamma)
        self.num_timesteps = num_timesteps
        betas = linear_betas(num_timesteps, beta_start, beta_end)
        self._set_betas(betas)

    def _set_betas(self, betas: torch.Tensor) -> None:
        self.betas = betas
        alphas = 1.0 - betas
        self.alphas_cumprod = torch.cumprod(alphas, 0)
        self.alphas_cumprod_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])
        self.sqrt_alphas_cumprod = self.alphas_cumprod.sqrt()
        self.sqrt_one_minus_alphas_cumprod = (1.0 - self.alphas_cumprod).sqrt()
        self.sqrt_recip_alphas_cumprod = (1.0 / self.alphas_cumprod).sqrt()
        self.sqrt_recipm1_alphas_cumprod = (1.0 / self.alphas_cumprod - 1).sqrt()
        self.posterior_variance = betas * (1.0 - self.alphas_cumprod_prev) / (1.0 - self.alphas_cumprod)
        # log of the posterior variance, clipped: at t = 0 it is 0, so use the t = 1 value (IDDPM)
        pv = self.posterior_variance
        self.posterior_log_variance_clipped = torch.log(torch.cat([pv[1:2], pv[1:]])) if len(pv) > 1 else torch.log(betas)
        self.posterior_mean_coef1 = betas * self.alphas_cumprod_prev.sqrt() / (1.0 - self.alphas_cumprod)
        self.posterior_mean_coef2 = (1.0 - self.alphas_cumprod_prev) * alphas.sqrt() / (1.0 - self.alphas_cumprod)

    @classmethod
    def respaced(cls, steps: int, num_timesteps: int = 1000) -> tuple["GaussianDiffusion", list[int]]:
        """IDDPM's respaced process (betas recomputed from alphas_cumprod at the kept steps) and the
        kept original timesteps; used to check the diffusers sampler's variance."""
        base = cls(num_timesteps)
        kept = space_timesteps(num_timesteps, steps)
        last, new_betas = 1.0, []
        for t in kept:
            acp = float(base.alphas_cumprod[t])
            new_betas.append(1 - acp / last)
            last = acp
        d = cls.__new__(cls)
        d.num_timesteps = len(kept)
        d._set_betas(torch.tensor(new_betas, dtype=torch.float64))
        return d, kept

    @staticmethod
    def _extract(arr: torch.Tensor, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """arr (T,) at t (B,) -> (B, 1, ..., 1) broadcastable to x, in x's dtype/device."""
        out = arr.to(t.device)[t].to(x.dtype)
        return out.view(-1, *([1] * (x.dim() - 1)))

    # -- forward process -----------------------------------------------------------------------
    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """x0 (B, ...), t (B,) -> x_t = sqrt(acp) x0 + sqrt(1 - acp) noise."""
        if noise is None:
            noise = torch.randn_like(x0)
        return self._extract(self.sqrt_alphas_cumprod, t, x0) * x0 + self._extract(self.sqrt_one_minus_alphas_cumprod, t, x0) * noise

    def q_posterior(self, x0, x_t, t):
        """Mean and clipped log-variance of q(x_{t-1} | x_t, x0)."""
        mean = self._extract(self.posterior_mean_coef1, t, x_t) * x0 + self._extract(self.posterior_mean_coef2, t, x_t) * x_t
        return mean, self._extract(self.posterior_log_variance_clipped, t, x_t)

    def p_mean_variance(self, model_output: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> dict:
        """model_output (..., 2C, H, W) = (eps, v in [-1, 1]) -> mean, log_variance, pred_xstart."""
        eps, v = model_output.chunk(2, dim=-3)
        min_log = self._extract(self.posterior_log_variance_clipped, t, x_t)
        max_log = self._extract(torch.log(self.betas), t, x_t)
        frac = (v + 1) / 2
        log_variance = frac * max_log + (1 - frac) * min_log
        pred_xstart = self.predict_x0_from_eps(x_t, t, eps)
        mean, _ = self.q_posterior(pred_xstart, x_t, t)
        return {"mean": mean, "log_variance": log_variance, "pred_xstart": pred_xstart, "eps": eps}

    def predict_x0(self, model_output: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The x0 estimate from the first C channels of the model output, whatever the prediction."""
        C = x_t.shape[-3]
        out = model_output.narrow(-3, 0, C)
        if self.prediction == "x0":
            return out
        if self.prediction == "v":
            return self._extract(self.sqrt_alphas_cumprod, t, x_t) * x_t - self._extract(self.sqrt_one_minus_alphas_cumprod, t, x_t) * out
        return self.predict_x0_from_eps(x_t, t, out)

    def predict_x0_from_eps(self, x_t, t, eps):
        """x0 = (x_t - sqrt(1 - acp) eps) / sqrt(acp), in the schedule's exact float64 coefficients."""
        return self._extract(self.sqrt_recip_alphas_cumprod, t, x_t) * x_t - self._extract(self.sqrt_recipm1_alphas_cumprod, t, x_t) * eps

    def _direct_losses(self, out, x0, x_t, t, noise) -> dict[str, torch.Tensor]:
        """x0 / v prediction (no learned variance): weighted MSE on the predicted quantity."""
        C = x0.shape[-3]
        pred = out.narrow(-3, 0, C)
        a, s = self._extract(self.sqrt_alphas_cumprod, t, x0), self._extract(self.sqrt_one_minus_alphas_cumprod, t, x0)
        target = x0 if self.prediction == "x0" else a * noise - s * x0
        mse = mean_flat((pred.float() - target.float()) ** 2)
        if self.loss_weighting == "min_snr":
            snr = (self.alphas_cumprod / (1 - self.alphas_cumprod)).to(t.device)[t].float()
            w = snr.clamp(max=self.min_snr_gamma)                 # on the x0 loss
            if self.prediction == "v":
                w = w / (snr + 1)                                 # v-MSE = (snr + 1) x0-MSE
            loss = w * mse
        else:
            loss = mse
        return {"loss": loss, "mse": mse, "vb": torch.zeros_like(mse)}

    # -- loss ----------------------------------------------------------------------------------
    def training_losses(self, model_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor,
                        t: torch.Tensor, noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """model_fn(x_t, t) -> (..., 2C, H, W). Returns {"loss", "mse", "vb"}, each (B,)."""
        if noise is None:
            noise = torch.randn_like(x0)
        x_t = self.q_sample(x0, t, noise)
        out = model_fn(x_t, t)
        C = x0.shape[-3]
        if self.prediction != "eps":
            return self._direct_losses(out, x0, x_t, t, noise)
        if out.shape[-3] != 2 * C:
            raise ValueError(f"model output has {out.shape[-3]} channels on dim -3, expected {2 * C} (learn_sigma)")
        eps, v = out.split(C, dim=-3)
        mse = mean_flat((noise - eps) ** 2)
        # VB: only the variance learns from it (mean detached), as in IDDPM's hybrid loss
        pm = self.p_mean_variance(torch.cat([eps.detach(), v], dim=-3), x_t, t)
        true_mean, true_logvar = self.q_posterior(x0, x_t, t)
        kl = mean_flat(normal_kl(true_mean, true_logvar, pm["mean"], pm["log_variance"])) / math.log(2.0)
        nll = -mean_flat(discretized_gaussian_log_likelihood(x0, pm["mean"], 0.5 * pm["log_variance"])) / math.log(2.0)
        vb = torch.where(t == 0, nll, kl)
        return {"loss": mse + vb, "mse": mse, "vb": vb}
