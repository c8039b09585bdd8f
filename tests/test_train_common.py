"""Shared helpers for the training tests (no tests here): a tiny dataset and tiny overrides."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def tiny_dataset(root: Path, n_traj: int = 3, length: int = 40, size: int = 16) -> Path:
    from drnwm.data.testing import make_tiny_dataset

    names = make_tiny_dataset(root, n_traj=n_traj, length=length, size=(size, size), seed=0)
    make_tiny_dataset(root, n_traj=n_traj, length=length, size=(size, size), seed=0,
                      splits={"train": names, "val": names[:1], "test": names[:1]})
    return root


def tiny_overrides(data: Path, out: Path, **extra) -> list[str]:
    """A CDiT-micro (16 tokens) on 16 px frames, pixel tokenizer with 2 x 2 space-to-depth."""
    ov = {
        "data.root": str(data), "data.name": "null", "data.splits_dir": "null", "data.image_size": "16",
        "data.latent_cache": "null", "data.num_workers": "0",
        "model.arch": "CDiT-micro", "model.hidden_size": "null", "model.patch_size": "null",
        "model.depth": "null", "model.num_heads": "null", "tokenizer.name": "pixel", "tokenizer.path": "null",
        "tokenizer.space_to_depth": "2",
        "train.out_dir": str(out), "train.batch_size": "4", "train.steps": "6", "train.ckpt_every": "3",
        "train.log_every": "1", "train.preview_every": "0", "train.threads": "1", "train.tensorboard": "false",
        "train.device": "cpu", "train.bf16": "false",
        "recipe.goal_range": "8", "recipe.max_jump": "8", "optim.lr": "1e-3", "optim.warmup_steps": "0",
        "optim.ema_decay": "0.9", "optim.grad_clip": "1.0",
    }
    ov.update({k: str(v) for k, v in extra.items()})
    return [f"{k}={v}" for k, v in ov.items()]


def cli(*args: str, env_extra: dict | None = None, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env_extra or {})}
    return subprocess.run([PY, "-m", "drnwm.cli", *args], cwd=REPO, env=env, capture_output=True, text=True, **kw)


def nwm_like_init(path: Path, adaln_noise: float = 0.2, seed: int = 0) -> Path:
    """A CDiT-micro (8 x 8 x 12 latents) in NWM's checkpoint layout whose adaLN weights are NOT zero.

    DiT-style adaLN-zero initialisation makes every block the identity, so masks (or anything the
    attention sees) cannot change the output of an untrained model; with non-zero adaLN weights they can.
    """
    import argparse

    import torch

    from drnwm.models import CDiT, cdit_config

    g = torch.Generator().manual_seed(seed)
    sd = CDiT(cdit_config("CDiT-micro", input_size=8, in_channels=12)).state_dict()
    sd = {k: v + adaln_noise * torch.randn(v.shape, generator=g) if "adaLN" in k else v for k, v in sd.items()}
    torch.save({"model": sd, "ema": sd, "opt": {}, "epoch": 0, "train_steps": 0,
                "args": argparse.Namespace(model="CDiT-micro")}, path)
    return path


def restrict_mask_cache(cache: Path, out: Path) -> Path:
    """A copy of a mask cache with every triplet ungated (reliability 1) and identity masks (each
    goal token sees only the same-position token of the last context frame / the anchor)."""
    import shutil

    import numpy as np
    import torch
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    from drnwm.masks.cache import pack

    shutil.copytree(cache, out)
    for f in sorted(Path(out).glob("*.safetensors")):
        with safe_open(str(f), "np") as h:
            meta = h.metadata()
        d = load_file(str(f))
        n, L = len(d["index"]), int(meta["L"])
        eye = pack(torch.eye(L, dtype=torch.bool).expand(n, L, L))
        d.update(M_past=eye, M_fut=eye, gated=np.zeros(n, np.uint8), reliability=np.ones(n, np.float32))
        save_file(d, str(f), metadata=meta)
    return Path(out)
