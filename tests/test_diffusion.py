"""Gaussian diffusion (NWM schedule, eps + VB loss) and the diffusers-based samplers."""

from __future__ import annotations

import math

import pytest
import torch

from drnwm.diffusion import GaussianDiffusion, make_sampler, space_timesteps


def test_schedule_is_nwm():
    d = GaussianDiffusion()
    assert d.num_timesteps == 1000
    assert math.isclose(float(d.betas[0]), 1e-4) and math.isclose(float(d.betas[-1]), 0.02)
    assert float(d.alphas_cumprod[-1]) < 1e-4


@pytest.mark.parametrize("shape", [(3, 4, 8, 8), (3, 2, 4, 8, 8)])
def test_losses_shapes_and_perfect_model(shape):
    d = GaussianDiffusion()
    x0 = torch.randn(shape).clamp(-1, 1)
    noise = torch.randn(shape)
    t = torch.tensor([0, 17, 999])

    def oracle(x_t, tt):  # exact eps; v = -1 -> log variance = the true posterior's (clipped)
        return torch.cat([noise, -torch.ones_like(noise)], dim=-3)

    out = d.training_losses(oracle, x0, t, noise)
    assert set(out) == {"loss", "mse", "vb"} and all(v.shape == (3,) for v in out.values())
    assert out["mse"].abs().max() < 1e-6
    assert out["vb"][1:].abs().max() < 1e-4  # KL(true posterior || itself) = 0 for t > 0
    zero = lambda x_t, tt: torch.zeros(*x_t.shape[:-3], 2 * x_t.shape[-3], *x_t.shape[-2:])  # noqa: E731
    bad = d.training_losses(zero, x0, t, noise)
    assert (bad["mse"] > 0.5).all() and (bad["vb"][1:] > out["vb"][1:]).all()


def test_vb_does_not_train_the_mean():
    d = GaussianDiffusion()
    x0, noise, t = torch.randn(2, 4, 4, 4), torch.randn(2, 4, 4, 4), torch.tensor([5, 500])
    w = torch.zeros(8, requires_grad=True)

    def model(x_t, tt):
        return x_t.repeat_interleave(2, dim=-3)[:, :8] * 0 + w.view(1, 8, 1, 1)

    d.training_losses(model, x0, t, noise)["vb"].sum().backward()
    assert w.grad[:4].abs().max() == 0 and w.grad[4:].abs().max() > 0


def test_ddpm_respaced_variance_matches_iddpm():
    steps = 25
    sampler = make_sampler("ddpm", steps)
    respaced, kept = GaussianDiffusion.respaced(steps)
    assert sampler.timesteps == kept[::-1] and kept[0] == 0 and kept[-1] == 999
    v = torch.rand(1, 4, 2, 2) * 2 - 1
    for i in range(1, len(kept)):  # skip the last step (t = 0): no noise is added there
        t = kept[i]
        ours = sampler.scheduler._get_variance(t, predicted_variance=v)
        frac = (v.double() + 1) / 2
        want = frac * math.log(float(respaced.betas[i])) + (1 - frac) * float(respaced.posterior_log_variance_clipped[i])
        torch.testing.assert_close(ours.double(), want, atol=2e-4, rtol=1e-4)


@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
def test_oracle_model_recovers_x0(kind):
    d = GaussianDiffusion()
    x0 = torch.rand(2, 3, 4, 4) * 2 - 1

    def oracle(x_t, t):  # eps implied by x_t and the known x0; minimal variance
        a = d._extract(d.alphas_cumprod, t, x_t)
        eps = (x_t - a.sqrt() * x0) / (1 - a).sqrt()
        return torch.cat([eps, -torch.ones_like(eps)], dim=-3)

    sampler = make_sampler(kind, 20)
    out = sampler.sample(oracle, torch.randn(2, 3, 4, 4, generator=torch.Generator().manual_seed(0)),
                         generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(out, x0, atol=1e-3, rtol=0)


def test_sampler_seeded_and_batched():
    def model(x_t, t):
        return torch.cat([0.1 * x_t, torch.zeros_like(x_t)], dim=-3)

    s = make_sampler("ddpm", 10)
    noise = torch.randn(3, 2, 3, 4, 4)  # (B, K, C, H, W)
    a = s.sample(model, noise, generator=torch.Generator().manual_seed(7))
    b = s.sample(model, noise, generator=torch.Generator().manual_seed(7))
    c = s.sample(model, noise, generator=torch.Generator().manual_seed(8))
    assert a.shape == noise.shape and torch.equal(a, b) and not torch.equal(a, c)
    calls = []
    make_sampler("ddim", 5).sample(lambda x, t: calls.append(t) or torch.cat([x, x], -3), torch.randn(2, 3, 4, 4))
    assert [int(t[0]) for t in calls] == [999, 799, 599, 399, 199] and calls[0].shape == (2,)


def test_space_timesteps():
    assert space_timesteps(1000, 250)[:3] == [0, 4, 8] and len(space_timesteps(1000, 250)) == 250
    with pytest.raises(ValueError):
        space_timesteps(10, 20)


def test_clip_x0_keeps_a_bad_model_in_range():
    """A model whose eps is wrong drives unclipped DDIM/DDPM far outside the data range; with
    clip_x0 = 1 (pixel latents) every sample stays in [-1, 1], and clipping never changes the
    result of a perfect model on in-range data."""
    from drnwm.diffusion import GaussianDiffusion, make_sampler

    g = torch.Generator().manual_seed(0)
    noise = torch.randn(2, 3, 8, 8, generator=g)
    bad = lambda x, t: torch.cat([-3 * x, torch.zeros_like(x)], 1)  # noqa: E731
    for kind in ("ddim", "ddpm"):
        free = make_sampler(kind, 10).sample(bad, noise, generator=torch.Generator().manual_seed(1))
        clipped = make_sampler(kind, 10, clip_x0=1.0).sample(bad, noise, generator=torch.Generator().manual_seed(1))
        assert free.abs().max() > 2
        assert clipped.abs().max() <= 1.0 + 1e-5
    # Perfect model on data in [-0.9, 0.9]: clipping is a no-op for DDIM.
    d = GaussianDiffusion()
    x0 = torch.rand(2, 3, 8, 8, generator=g) * 1.8 - 0.9
    abar = d.alphas_cumprod.float()

    def perfect(x, t):
        a = abar[t].view(-1, 1, 1, 1)
        return torch.cat([(x - a.sqrt() * x0) / (1 - a).sqrt(), torch.zeros_like(x)], 1)

    out_free = make_sampler("ddim", 10).sample(perfect, noise)
    out_clip = make_sampler("ddim", 10, clip_x0=1.0).sample(perfect, noise)
    torch.testing.assert_close(out_clip, out_free, atol=1e-4, rtol=0)
    torch.testing.assert_close(out_clip, x0, atol=1e-3, rtol=0)


@pytest.mark.parametrize("num_timesteps", [1000, 100])
def test_samplers_use_the_training_beta_schedule(num_timesteps):
    """One schedule: the diffusers schedulers' betas are GaussianDiffusion's (float32), also for a
    process of other than 1000 steps (IDDPM's scaled endpoints)."""
    betas = GaussianDiffusion(num_timesteps).betas
    for kind in ("ddim", "ddpm"):
        sched = make_sampler(kind, 10, num_train_timesteps=num_timesteps).scheduler
        torch.testing.assert_close(sched.betas.double(), betas, atol=1e-9, rtol=1e-6)
        torch.testing.assert_close(sched.alphas_cumprod.double(), GaussianDiffusion(num_timesteps).alphas_cumprod,
                                   atol=1e-6, rtol=1e-4)


def test_ddpm_per_sample_generators_make_each_sample_independent_of_its_batch():
    """With one generator per sample, DDPM's step noise of a sample is its own: the same sample
    drawn alone or beside others gives the same x0; with one shared generator it would not."""
    from drnwm.diffusion.samplers import Sampler

    s = Sampler("ddpm", steps=4)

    def model_fn(x, t):  # an eps model with a learned-range variance channel block
        return torch.cat([0.1 * x, torch.zeros_like(x)], dim=-3)

    noise = torch.randn(3, 2, 4, 4, 4, generator=torch.Generator().manual_seed(0))
    gens = lambda: [torch.Generator().manual_seed(10 + i) for i in range(3)]  # noqa: E731
    together = s.sample(model_fn, noise, generator=gens())
    alone = torch.cat([s.sample(model_fn, noise[i:i + 1], generator=[gens()[i]]) for i in range(3)])
    assert torch.equal(together, alone)
    shared = s.sample(model_fn, noise, generator=torch.Generator().manual_seed(10))
    assert not torch.allclose(shared, together)
    with pytest.raises(ValueError, match="one per sample"):
        s.sample(model_fn, noise, generator=gens()[:2])
