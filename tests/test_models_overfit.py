"""A tiny CDiT and a tiny AC-DiT memorise a handful of synthetic-world samples on CPU, and the
sampler then reproduces the memorised frames (PSNR printed; run with -s to see it)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drnwm.diffusion import GaussianDiffusion, make_sampler
from drnwm.geometry.se2 import relative_pose
from drnwm.models import ACDiT, CDiT, cdit_config

S, N_SAMPLES, STEPS, BATCH = 8, 4, 400, 32
STARTS = [10 * i for i in range(N_SAMPLES)]  # well-separated samples along one trajectory


@pytest.fixture(scope="module")
def world_frames():
    world_mod = pytest.importorskip("drnwm.synthetic")
    world = world_mod.World.from_seed(0)
    poses = world.sample_trajectory(4 + 10 * N_SAMPLES, np.random.default_rng(0))
    rgb, _ = world.render_many(poses, world_mod.default_camera(S))
    return torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 127.5 - 1, torch.from_numpy(poses)


def psnr(a, b):
    """(B, ...) images in [-1, 1] -> (B,) dB."""
    mse = ((a.clamp(-1, 1) - b) ** 2).flatten(1).mean(1)
    return 10 * torch.log10(4.0 / mse)


def train(loss_fn, params, steps=STEPS, lr=3e-3, batch=BATCH):
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0)
    for _ in range(steps):
        loss = loss_fn(torch.randint(0, 1000, (batch,)), None).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def eval_loss(loss_fn):
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        return float(loss_fn(torch.randint(0, 1000, (64,), generator=g), g).mean())


def check_memorised(samples, targets, name, margin_db=3.0, min_db=18.0):
    """samples, targets (N_SAMPLES, K, 3, S, S): each sample's frames vs its own / other samples'."""
    own = psnr(samples.flatten(0, 1), targets.flatten(0, 1))
    others = torch.stack([psnr(samples.flatten(0, 1), targets.roll(s, 0).flatten(0, 1))
                          for s in range(1, len(targets))]).max(0).values
    print(f"\n{name}: PSNR to the memorised frame {own.mean():.1f} dB (best other frame {others.mean():.1f} dB)")
    assert own.mean() > others.mean() + margin_db and own.mean() > min_db


def test_tiny_cdit_overfits(world_frames):
    frames, poses = world_frames
    ctx = torch.stack([frames[i:i + 4] for i in STARTS])
    tgt = torch.stack([frames[i + 5] for i in STARTS])
    act = torch.stack([relative_pose(poses[i + 3], poses[i + 5]) for i in STARTS]).float()
    rel = torch.full((N_SAMPLES,), 2 / 128)
    model, d = CDiT(cdit_config("CDiT-micro")), GaussianDiffusion()

    def loss_fn(t, g):
        idx = torch.arange(len(t)) % N_SAMPLES
        noise = torch.randn(len(t), 3, S, S, generator=g)
        return d.training_losses(lambda x, tt: model(x, tt, act[idx], ctx[idx], rel[idx]), tgt[idx], t, noise)["loss"]

    before = eval_loss(loss_fn)
    train(loss_fn, model.parameters())
    after = eval_loss(loss_fn)
    print(f"\nCDiT-micro loss {before:.3f} -> {after:.4f} ({before / after:.0f}x) in {STEPS} steps")
    assert after < before / 10
    model.eval()
    out = make_sampler("ddim", 50).sample(lambda x, t: model(x, t, act, ctx, rel),
                                          torch.randn(N_SAMPLES, 3, S, S, generator=torch.Generator().manual_seed(1)))
    check_memorised(out[:, None], tgt[:, None], "CDiT-micro DDIM-50")


def test_tiny_acdit_overfits(world_frames):
    frames, poses = world_frames
    K = 2
    ctx = torch.stack([frames[i:i + 4] for i in STARTS])          # past: i..i+3
    tgt = torch.stack([frames[i + 4:i + 4 + K] for i in STARTS])   # chunk: i+4, i+5
    fut = torch.stack([frames[i + 4 + K] for i in STARTS])         # anchor: i+6
    act = torch.stack([torch.stack([relative_pose(poses[i + 3], poses[i + 4 + k]) for k in range(K)])
                       for i in STARTS]).float()
    inv = torch.stack([torch.stack([relative_pose(poses[i + 4 + K], poses[i + 4 + k]) for k in range(K)])
                       for i in STARTS]).float()
    rel = torch.tensor([1.0, 2.0]).expand(N_SAMPLES, K) / 128
    rel_f = (torch.tensor([1.0, 2.0]) - 3).expand(N_SAMPLES, K) / 128
    model = ACDiT.from_cdit(CDiT(cdit_config("CDiT-micro")), chunk_size=K)
    d = GaussianDiffusion()

    def fn(idx):
        return lambda x, tt: model(x, tt, act[idx], rel[idx], ctx[idx], fut[idx], inv[idx], rel_f[idx])

    def loss_fn(t, g):
        idx = torch.arange(len(t)) % N_SAMPLES
        noise = torch.randn(len(t), K, 3, S, S, generator=g)
        return d.training_losses(fn(idx), tgt[idx], t, noise)["loss"]

    before = eval_loss(loss_fn)
    train(loss_fn, model.parameters(), batch=BATCH // K)  # same number of frames per step
    after = eval_loss(loss_fn)
    gates = float(torch.stack([b.gate_fut.detach().abs().mean() for b in model.blocks]).mean())
    print(f"\nAC-DiT-micro loss {before:.3f} -> {after:.4f} ({before / after:.0f}x); |gate_fut| {gates:.3f}, "
          f"gamma_cond {float(model.gamma_cond.detach()):.3f}")
    # measured: loss 1.017 -> 0.0492 (21x), |gate_fut| 0.027 from 0 at init; bounds 10x and 0.01 (~2.7x margin)
    assert after < before / 10 and gates > 0.01
    model.eval()
    out = make_sampler("ddim", 50).sample(fn(torch.arange(N_SAMPLES)),
                                          torch.randn(N_SAMPLES, K, 3, S, S, generator=torch.Generator().manual_seed(1)))
    # half the chunks per step of the CDiT test (same frames): memorised less far at this budget
    check_memorised(out, tgt, "AC-DiT-micro DDIM-50", margin_db=1.0, min_db=14.0)
