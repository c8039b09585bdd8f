"""Every evaluation metric against an independent computation (tiny, seeded)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drnwm.errors import MissingWeightsError
from drnwm.metrics import perceptual as P


def _images(n=4, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(n, 3, 8, 8, generator=g)
    return torch.nn.functional.interpolate(base, size=(size, size), mode="bilinear", align_corners=False) * 2 - 1


def test_psnr_matches_hand_computation():
    a, b = _images(3), _images(3, seed=1)
    x, y = (a.numpy() + 1) / 2, (b.numpy() + 1) / 2
    want = [10 * math.log10(1.0 / np.mean((x[i] - y[i]) ** 2)) for i in range(3)]
    np.testing.assert_allclose(P.psnr(a, b).numpy(), want, rtol=1e-5)
    assert float(P.psnr(a, a)[0]) == pytest.approx(50.0)  # capped: identical frames


def test_ssim_matches_kornia():
    import kornia

    a = _images(2)
    b = (a + 0.2 * torch.randn_like(a)).clamp(-1, 1)
    want = kornia.metrics.ssim((a + 1) / 2, (b + 1) / 2, 11, max_val=1.0, padding="same").mean((1, 2, 3))
    np.testing.assert_allclose(P.ssim(a, b).numpy(), want.numpy(), atol=2e-3)
    np.testing.assert_allclose(P.ssim(a, a).numpy(), 1.0, atol=1e-5)


def test_lpips_random_backbone_zero_on_identity_and_monotonic():
    m = P.LPIPSMetric(random_backbone=True)
    x = _images(2, 64)
    assert torch.allclose(m(x, x), torch.zeros(2), atol=1e-6)
    noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(3))
    d = [float(m(x, (x + s * noise).clamp(-1, 1)).mean()) for s in (0.05, 0.2, 0.6)]
    assert d[0] < d[1] < d[2]


def test_lpips_needs_a_local_backbone_and_loads_torchvision_alexnet(tmp_path, monkeypatch):
    monkeypatch.delenv(P.LPIPS_BACKBONE_ENV, raising=False)
    with pytest.raises(MissingWeightsError, match="LPIPS_BACKBONE"):
        P.LPIPSMetric()
    with pytest.raises(MissingWeightsError, match="not found"):
        P.LPIPSMetric(tmp_path / "nope.pth")
    import torchvision

    torch.manual_seed(5)
    alex = torchvision.models.alexnet(weights=None)
    path = tmp_path / "alexnet.pth"
    torch.save(alex.state_dict(), path)
    m = P.LPIPSMetric(path)
    assert torch.equal(m.net.state_dict()["net.slice3.6.weight"], alex.features[6].weight)
    assert torch.equal(m.net.state_dict()["net.slice5.10.bias"], alex.features[10].bias)
    bad = tmp_path / "bad.pth"
    torch.save({"foo": torch.zeros(1)}, bad)
    with pytest.raises(MissingWeightsError, match="not an AlexNet"):
        P.LPIPSMetric(bad)


def test_frechet_distance_matches_closed_form_for_diagonal_gaussians():
    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 1.0, (4000, 3)) * [1.0, 2.0, 0.5]
    b = rng.normal(0.5, 1.0, (4000, 3)) * [2.0, 1.0, 0.5]
    ma, mb = a.mean(0), b.mean(0)
    va, vb = a.var(0, ddof=1), b.var(0, ddof=1)
    # independent: the exact formula for (nearly) diagonal covariances, with the off-diagonals kept tiny
    want_diag = ((ma - mb) ** 2).sum() + (va + vb - 2 * np.sqrt(va * vb)).sum()
    got = P.frechet_distance(a, b)
    assert got == pytest.approx(want_diag, rel=0.02)
    assert P.frechet_distance(a, a) == pytest.approx(0.0, abs=1e-6)
    # and the full formula on the sample (ddof 1) covariances with scipy's sqrtm: agrees to 5e-16
    # relative (measured; N = 4000 > D = 3 takes the sqrtm branch), so 1e-9 catches e.g. ddof 0 (4e-4)
    assert got == pytest.approx(_frechet_by_sqrtm(a, b), rel=1e-9)


def _frechet_by_sqrtm(a, b):
    import scipy.linalg

    ca, cb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = scipy.linalg.sqrtm(ca @ cb)
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(ca) + np.trace(cb) - 2 * np.real(np.trace(covmean)))


@pytest.mark.parametrize("n_a,n_b,d", [(20, 23, 64), (40, 43, 128), (12, 15, 300)])
def test_frechet_nuclear_norm_branch_matches_sqrtm(n_a, n_b, d):
    """N_a N_b <= D^2 (every FID with N <= 2048 on 2048-d features) takes the nuclear-norm branch;
    it must equal the textbook formula with scipy's sqrtm. Measured relative gap 1.2e-8 to 2.3e-8
    (sqrtm's own error on the singular product); bound 1e-6. Unequal N catches a mixed-up n_a / n_b."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(n_a, d)) @ rng.normal(size=(d, d)) * 0.3
    b = rng.normal(0.2, 1.0, (n_b, d))
    assert n_a * n_b <= d * d
    assert P.frechet_distance(a, b) == pytest.approx(_frechet_by_sqrtm(a, b), rel=1e-6)
    assert P.frechet_distance(b, a) == pytest.approx(_frechet_by_sqrtm(a, b), rel=1e-6)


@pytest.fixture(scope="module")
def inception():
    return P.InceptionFeatures()


def test_fid_self_is_zero_and_rises_with_noise(inception):
    x = _images(6, 32, seed=2)
    fx = inception(x)
    assert fx.shape == (6, 2048)
    assert P.frechet_distance(fx, fx) == pytest.approx(0.0, abs=1e-3)
    noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(4))
    fids = [P.frechet_distance(inception((x + s * noise).clamp(-1, 1)), fx) for s in (0.005, 0.01, 0.02)]
    assert 1e-3 < fids[0] < fids[1] < fids[2]


def test_inception_is_the_tf_fid_network(inception):
    """Same conv layout as torchvision's Inception v3 (minus the classifier / aux head) and the
    TF-FID signature: BatchNorm without a scale (gamma), eps 1e-3, max-pool branch in Mixed_7c."""
    import torchvision

    tv = torchvision.models.inception_v3(weights=None, aux_logits=False, init_weights=False)
    tv_shapes = sorted(tuple(m.weight.shape) for m in tv.modules() if isinstance(m, torch.nn.Conv2d))
    sd = inception.model.state_dict()
    ours = sorted(tuple(v.shape) for k, v in sd.items() if k.endswith(".weight") and v.ndim == 4)
    assert ours == tv_shapes
    assert not any(k.endswith(".gamma") for k in sd) and any(k.endswith(".beta") for k in sd)
    assert "max_pool2d" in inception.model.net.layers.mixed_10.tower_2_pool.code
    assert "avg_pool2d" in inception.model.net.layers.mixed_9.tower_2_pool.code


def test_missing_weights_are_reported_unavailable(tmp_path, monkeypatch):
    monkeypatch.setenv(P.FID_INCEPTION_ENV, str(tmp_path / "none.pt"))
    got = P.try_build(P.InceptionFeatures)
    assert isinstance(got, P.Unavailable) and "not found" in got.reason
    got = P.try_build(P.DreamSimMetric)
    assert isinstance(got, P.Unavailable) and "dreamsim" in got.reason.lower()
    assert got.to_json() == {"unavailable": got.reason}
