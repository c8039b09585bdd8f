"""The two training recipes, by name: what data, which model, which loss.

- `cdit`: NWM-style base training. Each sample: N context frames ending at t and G = 4 goals at
  offsets in [-64, 64]; every goal is one (context, goal) diffusion example
  (`train.losses.cdit`).
- `acdit`: DR-NWM fine-tuning of a CDiT. A mixture (`data.mixture`) of anchor samples (one jump of
  k in [1, max_jump] frames, no future anchor: the network acts as a CDiT) and chunk samples (K
  goal frames between the past context and a future anchor, forward and inverse actions, epipolar
  masks from a mask cache or computed from the poses: `masks.samples`) (`train.losses.acdit`).
  Ablations: model.use_future / use_mask / use_chunk_attn.

Each builder (`train.build`) turns a Config into the `Recipe` the trainer runs.
"""

from __future__ import annotations

from typing import Callable

import torch

from drnwm.train.build import Recipe, build_acdit, build_cdit
from drnwm.train.config import Config

RECIPE_BUILDERS: dict[str, Callable[[Config, torch.device], Recipe]] = {"cdit": build_cdit, "acdit": build_acdit}


def build_recipe(cfg: Config, device=torch.device("cpu")) -> Recipe:
    return RECIPE_BUILDERS[cfg.recipe.name](cfg, device)
