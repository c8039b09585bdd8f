"""Matchers (SIFT, LoFTR wiring with random weights) and match filters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drnwm.errors import MissingWeightsError
from drnwm.matching import (
    BorderFilter,
    ConfidenceFilter,
    LoFTRMatcher,
    SemanticFilter,
    SiftMatcher,
    SkyFilter,
    to_uint8_image,
)


@pytest.fixture(scope="module")
def pair():
    scene = pytest.importorskip("drnwm.synthetic.scene")
    world, cam = scene.World.from_seed(0), scene.default_camera(224)
    a = world.render(np.array([0.0, 0.0, 0.0]), cam, supersample=1)[0]
    b = world.render(np.array([0.4, 0.1, 0.15]), cam, supersample=1)[0]
    return a, b


def test_image_conversion_roundtrip():
    img = (np.random.default_rng(0).random((8, 10, 3)) * 255).astype(np.uint8)
    t = torch.from_numpy(img).permute(2, 0, 1).float() / 127.5 - 1
    assert np.array_equal(to_uint8_image(t), img)
    assert np.array_equal(to_uint8_image(img), img)
    with pytest.raises(ValueError):
        to_uint8_image(np.zeros((4, 4, 5), np.uint8))


def test_sift_matches_and_accepts_both_formats(pair):
    a, b = pair
    m = SiftMatcher()
    ka, kb, conf = m.match(a, b)
    assert ka.shape == kb.shape and ka.shape[1] == 2 and conf.shape == (len(ka),) and len(ka) >= 20
    assert ka.dtype == torch.float32 and (conf > 0).all() and (conf <= 1).all()
    ta = torch.from_numpy(a).permute(2, 0, 1).float() / 127.5 - 1
    tb = torch.from_numpy(b).permute(2, 0, 1).float() / 127.5 - 1
    ka2, kb2, _ = m.match(ta, tb)
    assert torch.allclose(ka, ka2) and torch.allclose(kb, kb2)


def test_black_and_blank_frames_give_no_matches(pair):
    a, _ = pair
    for other in (np.zeros_like(a), np.full_like(a, 128)):
        ka, kb, conf = SiftMatcher().match(a, other)
        assert ka.shape == (0, 2) and kb.shape == (0, 2) and conf.shape == (0,)


def test_filters(pair):
    a, b = pair
    ka, kb, conf = SiftMatcher().match(a, b)
    # Fisheye-like black border: the left 60 columns of image a go dark.
    a_dark = a.copy()
    a_dark[:, :60] = 0
    kd, _, _ = SiftMatcher(filters=[BorderFilter(margin=3)]).match(a_dark, b)
    assert len(kd) > 0 and (kd[:, 0] > 60 + 2).all()
    keep = ConfidenceFilter(0.5)(a, b, ka.numpy(), kb.numpy(), conf.numpy())
    assert np.array_equal(keep, conf.numpy() >= 0.5)
    # Semantic hook: drop the right half of both images.
    half = lambda img: np.arange(img.shape[1])[None, :].repeat(img.shape[0], 0) < img.shape[1] // 2  # noqa: E731
    ks, kbs, _ = SiftMatcher(filters=[SemanticFilter(half)]).match(a, b)
    assert len(ks) > 0 and (ks[:, 0] < 112.5).all() and (kbs[:, 0] < 112.5).all()
    # Sky heuristic: the synthetic sky (upper part, bright blue/white) is flagged, the ground is not.
    sky = SkyFilter().sky_mask(a)
    assert sky[:20].mean() > 0.5 and sky[150:].mean() == 0


def test_loftr_missing_weights(tmp_path):
    with pytest.raises(MissingWeightsError, match="loftr_missing.ckpt"):
        LoFTRMatcher(tmp_path / "loftr_missing.ckpt")


def test_loftr_wiring_random_weights(tmp_path, pair):
    from kornia.feature import LoFTR

    torch.manual_seed(0)
    path = tmp_path / "loftr_random.pt"
    torch.save(LoFTR(pretrained=None).state_dict(), path)
    m = LoFTRMatcher(path, threshold=0.0, device="cpu")
    a, b = pair
    small_a, small_b = a[::2, ::2].copy(), b[::2, ::2].copy()  # 112 x 112 to stay fast
    ka, kb, conf = m.match(small_a, small_b)
    assert ka.shape == kb.shape and ka.shape[1:] == (2,) and conf.shape == (len(ka),)
    assert ka.dtype == torch.float32 and conf.dtype == torch.float32
    if len(ka):
        assert (ka >= -0.5).all() and (ka <= 111.5).all()
    bad = tmp_path / "bad.pt"
    torch.save({"not": torch.zeros(1)}, bad)
    with pytest.raises(MissingWeightsError, match="not a LoFTR state dict"):
        LoFTRMatcher(bad)


def test_sift_upscale_finds_more_correct_matches_on_small_images():
    """64 px frames: detecting on a 4x enlarged image gives more matches, returned in the original
    pixel grid and consistent with the true epipolar geometry of the two poses."""
    scene = pytest.importorskip("drnwm.synthetic.scene")
    from drnwm.geometry.epipolar import epipolar_distance, fundamental_from_se2

    world, cam = scene.World.from_seed(0), scene.default_camera(64)
    pa, pb = np.array([0.0, 0.0, 0.0]), np.array([0.4, 0.1, 0.15])
    a, b = (world.render(p, cam, supersample=2)[0] for p in (pa, pb))
    ka1, _, _ = SiftMatcher().match(a, b)
    ka4, kb4, _ = SiftMatcher(upscale=4).match(a, b)
    assert len(ka4) >= 10 and len(ka4) > len(ka1)
    assert (ka4 >= -0.5).all() and (ka4 <= 63.5).all()  # original pixel grid, not the enlarged one
    F = fundamental_from_se2(torch.tensor(pa), torch.tensor(pb), cam)
    d = epipolar_distance(F, ka4.double(), kb4.double())
    assert d.median() < 1.0  # px at 64 px
    assert SiftMatcher(upscale=4).spec()["upscale"] == 4 and "upscale" not in SiftMatcher().spec()
    with pytest.raises(ValueError):
        SiftMatcher(upscale=0.5)
    report = []  # quoted in docs/masks.md ("Small images")
    for s in (1, 2, 4):
        ka, kb, _ = SiftMatcher(upscale=s).match(a, b)
        med = epipolar_distance(F, ka.double(), kb.double()).median() if len(ka) else float("nan")
        report.append(f"{s}x: {len(ka)} matches, median epipolar distance {float(med):.2f} px")
    print("64 px pair: " + "; ".join(report))
