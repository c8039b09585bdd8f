"""Goal costs: `cost(pred (B, 3, H, W), goal (B|1, 3, H, W)) -> (B,)`, lower is better.

- `lpips`: the paper's and NWM's cost (AlexNet LPIPS), through `drnwm.metrics.perceptual.LPIPSMetric`
  with the backbone from a local file (MissingWeightsError otherwise).
- `dreamsim`: optional, `drnwm.metrics.perceptual.DreamSimMetric` (package + local weights).
- `pixel`: mean squared error in [-1, 1] pixels (no weights; for offline runs and tests).
- `latent`: MSE between tokenizer latents (no weights beyond the tokenizer).
"""

from __future__ import annotations

from typing import Callable

import torch

from drnwm.errors import ConfigError
from drnwm.metrics.perceptual import DreamSimMetric, LPIPSMetric
from drnwm.tokenizers import build_tokenizer

Cost = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def pixel_mse(pred: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    return ((pred.float() - goal.float().expand_as(pred)) ** 2).flatten(1).mean(1)


class LatentMSE:
    def __init__(self, tokenizer):
        self.tokenizer = tokenizer

    @torch.no_grad()
    def __call__(self, pred: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        a = self.tokenizer.encode(pred)
        b = self.tokenizer.encode(goal.expand_as(pred))
        return ((a.float() - b.float()) ** 2).flatten(1).mean(1).cpu()


def make_cost(name: str, *, lpips_backbone: str | None = None, dreamsim_dir: str | None = None, tokenizer=None,
              device: str = "cpu") -> Cost:
    name = name.lower()
    if name in ("pixel", "pixel_mse", "mse"):
        return pixel_mse
    if name in ("latent", "latent_mse"):
        if tokenizer is None:
            tokenizer = build_tokenizer({"name": "pixel", "space_to_depth": 1})
        return LatentMSE(tokenizer)
    if name == "lpips":
        metric = LPIPSMetric(lpips_backbone, device=device)
        return lambda p, g: metric(p, g.expand_as(p))
    if name == "dreamsim":
        kwargs = {"weights_dir": dreamsim_dir} if dreamsim_dir else {}
        metric = DreamSimMetric(**kwargs, device=device)
        return lambda p, g: metric(p, g.expand_as(p))
    raise ConfigError(f"unknown cost {name!r}: use lpips, dreamsim, pixel or latent")
