"""The decoder fine-tune: the latents stay bit-identical, the decoder changes, the folder loads and
records what it did, a killed run resumes to the same weights, bad input fails clearly."""

from __future__ import annotations

import json

import pytest
import torch

from drnwm.data.gnm import GNMDataset
from drnwm.data.testing import make_tiny_dataset
from drnwm.errors import ConfigError, MissingWeightsError
from drnwm.tokenizers import AutoencoderTokenizer
from drnwm.tokenizers.decoder_finetune import PatchDiscriminator, encoder_sha256, finetune_decoder
from drnwm.tokenizers.train import load_split_frames, reconstruction_psnr, train_autoencoder


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("dec-data")
    # two train trajectories, one test trajectory
    make_tiny_dataset(root, n_traj=3, length=10, size=(16, 16),
                      splits={"train": ["traj_0", "traj_1"], "val": ["traj_2"], "test": ["traj_2"]})
    tok = root / "tok"
    train_autoencoder(root, tok, steps=40, batch_size=8, lr=3e-3, latent_channels=4, widths=(16, 16),
                      space_to_depth=2, progress=False, log=lambda *_: None)
    return root, tok


def _finetune(data, src, out, steps=12, stop_after=None, adv_weight=0.5):
    return finetune_decoder(src, data, out, steps=steps, batch_size=4, lr=1e-3, adv_weight=adv_weight, disc_start=4,
                            disc_width=8, latent_noise=0.1, ckpt_every=3, stop_after=stop_after, progress=False,
                            log=lambda *_: None)


def test_latents_unchanged_decoder_changed(source, tmp_path):
    data, src = source
    out = tmp_path / "ft"
    meta = _finetune(data, src, out)
    a, b = AutoencoderTokenizer(src), AutoencoderTokenizer(out)
    x = torch.rand(3, 3, 16, 16) * 2 - 1
    # every model trained on the source's latents still applies: the encoder is bit-identical
    assert torch.equal(a.encode(x), b.encode(x))
    assert (a.scale, a.shift) == (b.scale, b.shift)
    z = a.encode(x)
    assert not torch.allclose(a.decode(z), b.decode(z))
    # the recorded PSNR is what the folder gives, and the record names its source and loss
    test = load_split_frames(GNMDataset(data), "test", progress=False)
    assert reconstruction_psnr(b, test) == pytest.approx(meta["heldout_psnr_db"], abs=1e-2)
    written = json.loads((out / "tokenizer.json").read_text())
    assert written["decoder_finetune"]["adv_weight"] == 0.5
    assert written["decoder_finetune"]["source"] == str(src)
    assert written["decoder_finetune"]["encoder_sha256"] == encoder_sha256(a.vae) == encoder_sha256(b.vae)
    assert written["space_to_depth"] == 2 and "decoder fine-tuned" in (out / "README.md").read_text()


def test_reconstruction_only_control_fits_the_training_frames(source, tmp_path):
    data, src = source
    out = tmp_path / "ctrl"
    _finetune(data, src, out, steps=40, adv_weight=0.0)
    train = load_split_frames(GNMDataset(data), "train", progress=False)
    # the source was trained 40 steps; 40 more decoder steps on the same loss fit its frames better
    assert reconstruction_psnr(AutoencoderTokenizer(out), train) > reconstruction_psnr(AutoencoderTokenizer(src), train)


def test_resume_continues_to_the_same_weights(source, tmp_path):
    data, src = source
    _finetune(data, src, tmp_path / "whole")
    assert _finetune(data, src, tmp_path / "split", stop_after=6) is None  # "killed" after step 6 (adversarial on)
    _finetune(data, src, tmp_path / "split")
    a = AutoencoderTokenizer(tmp_path / "whole").vae.state_dict()
    b = AutoencoderTokenizer(tmp_path / "split").vae.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # other settings on the same folder are an error, not a silent mix
    with pytest.raises(ConfigError, match="other settings"):
        _finetune(data, src, tmp_path / "split", steps=20)


def test_bad_input_is_a_clear_error(source, tmp_path):
    data, src = source
    with pytest.raises(MissingWeightsError, match="drnwm tokenizer train"):
        _finetune(data, tmp_path / "nope", tmp_path / "out")
    with pytest.raises(ConfigError, match="source tokenizer folder"):
        _finetune(data, src, src)
    with pytest.raises(ConfigError, match=">= 0"):
        finetune_decoder(src, data, tmp_path / "o", adv_weight=-1, progress=False)


def test_discriminator_judges_patches():
    d = PatchDiscriminator(8)
    assert d(torch.zeros(2, 3, 64, 64)).shape == (2, 1, 16, 16)


def test_a_collapsed_discriminator_is_reported(source, tmp_path, monkeypatch):
    """A discriminator that says 0 to every frame has hinge loss 2 (no signal): the run warns once
    and records it, instead of silently letting the adaptive weight grow."""
    data, src = source
    monkeypatch.setattr(PatchDiscriminator, "forward", lambda self, x: self.net(x) * 0.0)
    said = []
    meta = finetune_decoder(src, data, tmp_path / "collapsed", steps=60, batch_size=2, adv_weight=0.5, disc_start=4,
                            disc_width=4, progress=False, log=said.append)
    assert meta["decoder_finetune"]["discriminator_collapsed"] is True
    assert meta["decoder_finetune"]["discriminator_hinge_last"] == pytest.approx(2.0)
    assert sum("discriminator has collapsed" in m for m in said) == 1


def test_a_discriminator_still_warming_up_is_not_reported(source, tmp_path):
    """A fresh discriminator also says about 0 to everything (hinge near 2): no warning before
    COLLAPSE_WINDOW adversarial steps."""
    data, src = source
    meta = _finetune(data, src, tmp_path / "ok")
    assert meta["decoder_finetune"]["discriminator_collapsed"] is False
    assert meta["decoder_finetune"]["discriminator_hinge_last"] is not None
