"""Wall time of a 16 s (64-frame) rollout in `ar`, `anchor/rolling` and `anchor/anchors` modes:
same model (a random-weight AC-DiT; in ar mode and for anchors it runs with future=None, i.e. as
a CDiT), same DDIM steps, same case, one run each. Target: anchor/anchors <= 0.5x ar.
No epipolar masks (no camera given), so the times compare the schedules themselves.
"""

from __future__ import annotations

import time

import torch

from drnwm.geometry.se2 import se2_compose
from drnwm.models import ACDiT, ACDiTConfig, cdit_config
from drnwm.rollout.api import RolloutCase
from drnwm.rollout.model import ModelWorldModel
from drnwm.rollout.rollout import build_schedule, rollout_batch
from drnwm.tokenizers import build_tokenizer
from drnwm.diffusion import make_sampler


def run(quick: bool = False) -> list[dict]:
    torch.manual_seed(0)
    size, steps, horizon = (8, 4, 64) if quick else (16, 10, 64)
    arch = "CDiT-micro" if quick else "CDiT-tiny"
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = ACDiT(ACDiTConfig(cdit=cdit_config(arch, input_size=size, in_channels=3), chunk_size=3))
    wm = ModelWorldModel(model, build_tokenizer({"name": "pixel"}), make_sampler("ddim", steps), spacing=0.25,
                         image_size=(size, size), device=device)
    step = torch.tensor([0.1, 0.0, 0.05], dtype=torch.float64)
    poses = [torch.zeros(3, dtype=torch.float64)]
    for _ in range(3 + horizon):
        poses.append(se2_compose(poses[-1], step))
    poses = torch.stack(poses)
    case = RolloutCase(torch.rand(4, 3, size, size) * 2 - 1, poses[:4], poses[4:])
    rows = []
    base = None
    for name, mode, chunk in (("ar", "ar", "rolling"), ("anchor/rolling", "anchor", "rolling"),
                              ("anchor/anchors", "anchor", "anchors")):
        sched = build_schedule(mode, horizon, chunk_context=chunk)
        rollout_batch(wm, [case], build_schedule(mode, 8, chunk_context=chunk))  # warm-up
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        rollout_batch(wm, [case], sched, seed=0)
        if device == "cuda":
            torch.cuda.synchronize()
        wall = time.perf_counter() - t0
        base = base if base is not None else wall
        rows.append({"metric": f"rollout_16s_{name}", "value": wall, "unit": "s", "calls": len(sched.calls),
                     "ratio_vs_ar": wall / base, "config": f"{arch} {size}px ddim{steps} {device}"})
    return rows
