"""The autoencoder tokenizer: trains on a dataset, writes a loadable folder, resumes, fails clearly."""

from __future__ import annotations

import json

import pytest
import torch

from drnwm.errors import ConfigError, MissingWeightsError
from drnwm.tokenizers import AutoencoderTokenizer, build_tokenizer
from drnwm.tokenizers.train import train_autoencoder
from drnwm.data.testing import make_tiny_dataset


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ae-data")
    # two train trajectories, one test trajectory
    make_tiny_dataset(root, n_traj=3, length=10, size=(16, 16),
                      splits={"train": ["traj_0", "traj_1"], "val": ["traj_2"], "test": ["traj_2"]})
    return root


def _train(data, out, steps, stop_after=None):
    return train_autoencoder(data, out, steps=steps, batch_size=8, lr=3e-3, latent_channels=4, widths=(16, 16),
                             space_to_depth=2, ckpt_every=5, stop_after=stop_after, progress=False,
                             log=lambda *_: None)


def test_trained_autoencoder_reconstructs_and_loads(tiny_data, tmp_path):
    out = tmp_path / "ae"
    meta = _train(tiny_data, out, 150)
    tok = build_tokenizer({"name": "autoencoder", "path": str(out)})
    assert isinstance(tok, AutoencoderTokenizer)
    assert tok.latent_shape(16) == (4, 4, 4) == tuple(meta["latent_shape"])
    x = torch.rand(2, 3, 16, 16) * 2 - 1
    z = tok.encode(x)
    assert z.shape == (2, 4, 4, 4)
    from drnwm.data.gnm import GNMDataset
    from drnwm.tokenizers.train import load_split_frames, reconstruction_psnr
    from drnwm.utils.images import from_uint8_tensor

    ds = GNMDataset(tiny_data)
    # the latents of the training frames have about zero mean and unit variance after scaling
    z = tok.encode(from_uint8_tensor(load_split_frames(ds, "train", progress=False)))
    assert abs(z.mean().item()) < 0.1 and z.std().item() == pytest.approx(1.0, abs=0.1)
    # the recorded held-out PSNR is what the folder gives on the test split
    test = load_split_frames(ds, "test", progress=False)
    assert reconstruction_psnr(tok, test) == pytest.approx(meta["heldout_psnr_db"], abs=1e-2)
    # it learned: on its training frames it beats the best constant (the mean frame) by far
    train = from_uint8_tensor(load_split_frames(ds, "train", progress=False))
    mse_const = ((train - train.mean(0)) ** 2).mean()
    assert reconstruction_psnr(tok, load_split_frames(ds, "train", progress=False)) > 10 * torch.log10(4 / mse_const).item() + 6
    assert json.loads((out / "tokenizer.json").read_text())["space_to_depth"] == 2
    assert (out / "README.md").is_file()


def test_resume_continues_to_the_same_weights(tiny_data, tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    _train(tiny_data, whole, 10)
    assert _train(tiny_data, split, 10, stop_after=4) is None  # "killed" after step 4
    _train(tiny_data, split, 10)  # resumes from train_state.pt at step 4
    a = AutoencoderTokenizer(whole).vae.state_dict()
    b = AutoencoderTokenizer(split).vae.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_missing_or_wrong_folder_is_a_clear_error(tmp_path):
    with pytest.raises(MissingWeightsError, match="drnwm tokenizer train"):
        AutoencoderTokenizer(tmp_path / "nope")
    with pytest.raises(ConfigError, match="needs 'path'"):
        build_tokenizer({"name": "autoencoder"})
