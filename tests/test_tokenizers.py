"""Pixel and SD-VAE tokenizers."""

from __future__ import annotations

import pytest
import torch

from drnwm.errors import ConfigError, MissingWeightsError
from drnwm.tokenizers import PixelTokenizer, SDVAETokenizer, build_tokenizer


@pytest.mark.parametrize("s", [1, 2])
def test_pixel_roundtrip(s):
    tok = build_tokenizer({"name": "pixel", "space_to_depth": s})
    x = torch.rand(2, 3, 8, 8) * 2 - 1
    z = tok.encode(x)
    assert z.shape == (2, *tok.latent_shape(8)) == (2, 3 * s * s, 8 // s, 8 // s)
    torch.testing.assert_close(tok.decode(z), x)
    assert tok.decode(z * 5).abs().max() <= 1
    assert build_tokenizer(tok.config()).space_to_depth == s


def test_sd_vae_random_small():
    tok = SDVAETokenizer.from_config()
    x = torch.rand(2, 3, 16, 16) * 2 - 1
    mean = tok.encode(x)
    assert mean.shape == (2, *tok.latent_shape(16))
    torch.testing.assert_close(tok.encode(x), mean)  # mean: deterministic
    s1 = tok.encode(x, sample=True, generator=torch.Generator().manual_seed(0))
    s2 = tok.encode(x, sample=True, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(s1, s2)
    assert not torch.allclose(s1, mean)
    out = tok.decode(mean * 50)
    assert out.shape == x.shape and out.abs().max() <= 1


def test_sd_vae_local_folder_and_224_shape(tmp_path):
    from diffusers import AutoencoderKL

    # sd-vae-ft-ema's layout (4 resolution levels, 4 latent channels), with tiny widths
    vae = AutoencoderKL(block_out_channels=(4, 4, 4, 4), down_block_types=("DownEncoderBlock2D",) * 4,
                        up_block_types=("UpDecoderBlock2D",) * 4, latent_channels=4, layers_per_block=1,
                        norm_num_groups=2)
    vae.save_pretrained(tmp_path / "vae")
    tok = build_tokenizer({"name": "sd-vae", "path": str(tmp_path / "vae")})
    assert tok.latent_shape(224) == (4, 28, 28)
    x = torch.rand(1, 3, 32, 32) * 2 - 1
    want = vae.encode(x).latent_dist.mean * 0.18215
    torch.testing.assert_close(tok.encode(x), want)
    assert tok.config()["path"] == str(tmp_path / "vae")


def test_missing_weights_and_bad_config(tmp_path):
    with pytest.raises(MissingWeightsError, match="sd-vae-ft-ema"):
        SDVAETokenizer(tmp_path / "absent")
    with pytest.raises(ConfigError):
        build_tokenizer({"name": "jpeg"})
    with pytest.raises(ConfigError):
        PixelTokenizer(0)
