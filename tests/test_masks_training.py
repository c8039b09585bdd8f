"""AC-DiT training on masks that restrict attention: a 64 px arcs world, masks.source poses with the
KLT matcher at 4x (the measured small-image setting), so that most chunk samples carry masks that
are not all True (at 16 px every mask in the other training tests is all True)."""

from __future__ import annotations

import argparse

import pytest
import torch
from test_train_common import REPO, tiny_overrides

from drnwm.train import load_config, train

ACDIT_CFG = REPO / "configs" / "synthetic-tiny-acdit.yaml"


@pytest.fixture(scope="module")
def arcs64(tmp_path_factory):
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("arcs64") / "data"
    generate_dataset(root, trajectories=2, frames=24, size=64, seed=0, test_fraction=0.0, progress=False,
                     profile="arcs")
    return root


def _init(path, seed=0):
    """A CDiT-micro for 16 x 16 x 48 latents (64 px, space-to-depth 4) in NWM's checkpoint layout,
    with non-zero adaLN weights (adaLN-zero would make every block the identity and hide the masks)."""
    from drnwm.models import CDiT, cdit_config

    g = torch.Generator().manual_seed(seed)
    sd = CDiT(cdit_config("CDiT-micro", input_size=16, in_channels=48)).state_dict()
    sd = {k: v + 0.2 * torch.randn(v.shape, generator=g) if "adaLN" in k else v for k, v in sd.items()}
    torch.save({"model": sd, "ema": sd, "opt": {}, "epoch": 0, "train_steps": 0,
                "args": argparse.Namespace(model="CDiT-micro")}, path)
    return path


def test_acdit_trains_with_masks_that_restrict_attention(arcs64, tmp_path):
    from drnwm.train.recipes import build_recipe

    init = _init(tmp_path / "init.pth.tar")

    def cfg_for(name, **extra):
        return load_config(ACDIT_CFG, tiny_overrides(arcs64, tmp_path / name, **{
            "data.image_size": 64, "tokenizer.space_to_depth": 4, "recipe.init": init, "train.steps": 2,
            "train.ckpt_every": 2, "recipe.chunk_fraction": 1.0, "masks.source": "poses", "masks.matcher": "klt",
            "masks.match_upscale": 4, **extra}))

    cfg = cfg_for("klt")
    recipe = build_recipe(cfg)
    assert recipe.export_meta["masks"]["matcher"] == "klt" and recipe.export_meta["masks"]["match_upscale"] == 4.0
    chunks = recipe.dataset.chunks
    items = [chunks[i] for i in range(0, len(chunks), 4)]
    restricting = sum(bool((~it["mask_past"]).any()) for it in items)
    gated = float(torch.cat([it["mask_reliability"] for it in items]).lt(0.1).float().mean())
    print(f"{restricting} of {len(items)} chunk samples restrict attention; {100 * gated:.0f}% of goals gated")
    assert restricting >= len(items) // 2 and gated < 0.5
    # the past and future masks differ (different source frames)
    assert any(not torch.equal(it["mask_past"], it["mask_future"]) for it in items)

    masked = train(cfg)["history"]
    none = train(cfg_for("none", **{"masks.source": "none"}))["history"]
    assert all(torch.isfinite(torch.tensor(h)).all() for h in (masked, none))
    print(f"losses with masks {masked}, without {none}")
    # the masks reach the model: the first losses are equal (CDiT's zero-initialised layers hide the
    # masks until one update), the second differs
    assert masked[0] == none[0] and abs(masked[1] - none[1]) > 1e-7, (masked, none)
