"""Issue 15: an NWM-layout checkpoint plus a local SD-VAE folder end to end: convert (a complete
folder: tokenizer, image size, model card), roll out 1 s, export back to NWM's layout (NWM's key
names, shapes and top-level entries), convert again (identical outputs); every mismatch between a
model and a dataset is a one-line error with exit code 2."""

from __future__ import annotations

import argparse
import json
import shutil
import sys

import pytest
import torch

from drnwm.models import CDiT, cdit_config, from_pretrained

world = pytest.importorskip("drnwm.synthetic")

SIZE = 16  # frames; the small VAE downsamples by 2 -> 4 x 8 x 8 latents, as SD-VAE's 224 -> 4 x 28 x 28
NWM_KEYS = {"model", "ema", "opt", "args", "epoch", "train_steps"}


def _main(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """`drnwm ARGS` through the real entry point: (exit code, stdout, stderr)."""
    from drnwm.cli import main

    monkeypatch.setattr(sys, "argv", ["drnwm", *args])
    code = 0
    try:
        main()
    except SystemExit as e:
        code = e.code or 0
    got = capsys.readouterr()
    return code, got.out, got.err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from drnwm.tokenizers import SDVAETokenizer

    root = tmp_path_factory.mktemp("nwm")
    torch.manual_seed(0)
    SDVAETokenizer.from_config().vae.save_pretrained(str(root / "vae"))  # an SD-VAE-shaped AutoencoderKL
    cdit = CDiT(cdit_config("CDiT-micro", input_size=SIZE // 2, in_channels=4))  # learn_sigma, as NWM
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in cdit.parameters():
            p.copy_(0.05 * torch.randn(p.shape, generator=g))
    sd = cdit.state_dict()
    opt = torch.optim.AdamW(cdit.parameters(), lr=8e-5, weight_decay=0)
    torch.save({"model": sd, "ema": sd, "opt": opt.state_dict(), "epoch": 2, "train_steps": 100,
                "args": argparse.Namespace(model="CDiT-micro")}, root / "cdit_micro_100.pth.tar")
    for name, size in (("data", SIZE), ("data8", 8)):
        world.generate_dataset(root / name, trajectories=2, frames=24, size=size, seed=0, test_fraction=0.5,
                               progress=False)
    return root


def _inputs():
    g = torch.Generator().manual_seed(5)
    n = SIZE // 2
    return (torch.randn(2, 4, n, n, generator=g), torch.tensor([3, 700]), torch.randn(2, 3, generator=g),
            torch.randn(2, 4, 4, n, n, generator=g), torch.rand(2, generator=g))


def test_convert_rollout_export_and_back(files, tmp_path, monkeypatch, capsys):
    ck, vae = files / "cdit_micro_100.pth.tar", files / "vae"
    code, out, err = _main(monkeypatch, capsys, "convert-nwm", str(ck), str(tmp_path / "m"), "--vae-path", str(vae),
                           "--image-size", str(SIZE))
    assert code == 0, err
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["tokenizer"] == {"name": "sd-vae", "path": str(vae)} and config["image_size"] == SIZE
    assert config["dataset"]["image_size"] == SIZE and "CDiT" in (tmp_path / "m" / "README.md").read_text()

    # 1 s rollout (4 frames at 4 fps) through the SD-VAE; --vae-path names a moved copy of the VAE
    shutil.copytree(vae, tmp_path / "vae-moved")
    code, out, err = _main(monkeypatch, capsys, "rollout", "--checkpoint", str(tmp_path / "m"), "--data",
                           str(files / "data"), "--horizon", "1s", "--steps", "2", "--out", str(tmp_path / "r"),
                           "--vae-path", str(tmp_path / "vae-moved"))
    assert code == 0, err
    assert len(list((tmp_path / "r" / "frames").glob("*.png"))) == 4

    # back to NWM's layout: its top-level entries, key names and shapes
    code, out, err = _main(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(tmp_path / "m"),
                           str(tmp_path / "back.pth.tar"))
    assert code == 0, err
    with torch.serialization.safe_globals([argparse.Namespace]):
        original = torch.load(ck, weights_only=True, map_location="cpu")
        back = torch.load(tmp_path / "back.pth.tar", weights_only=True, map_location="cpu")
    assert set(back) == NWM_KEYS and isinstance(back["args"], argparse.Namespace)
    assert back["args"].model == "CDiT-micro"
    for which in ("model", "ema"):
        assert {k: tuple(v.shape) for k, v in back[which].items()} == \
               {k: tuple(v.shape) for k, v in original[which].items()}
    assert set(back["opt"]) == {"state", "param_groups"}

    # and again: identical weights and outputs
    code, out, err = _main(monkeypatch, capsys, "convert-nwm", str(tmp_path / "back.pth.tar"), str(tmp_path / "m2"))
    assert code == 0, err
    a, _ = from_pretrained(tmp_path / "m")
    b, _ = from_pretrained(tmp_path / "m2")
    with torch.no_grad():
        assert torch.equal(a(*_inputs()), b(*_inputs()))
    assert all(torch.equal(v, original["ema"][k]) for k, v in b.state_dict().items())


def test_mismatches_are_one_line_errors(files, tmp_path, monkeypatch, capsys):
    ck, vae = files / "cdit_micro_100.pth.tar", files / "vae"
    assert _main(monkeypatch, capsys, "convert-nwm", str(ck), str(tmp_path / "m"), "--vae-path", str(vae))[0] == 0
    assert json.loads((tmp_path / "m" / "config.json").read_text())["image_size"] == SIZE  # inferred from the VAE

    def fails(*args):
        code, out, err = _main(monkeypatch, capsys, *args)
        assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, (code, err)
        return err

    roll = ["--horizon", "4", "--steps", "1", "--out", str(tmp_path / "o")]
    err = fails("rollout", "--checkpoint", str(tmp_path / "m"), "--data", str(files / "data8"), *roll)
    assert "16 x 16" in err and "8 x 8" in err  # image size: both values named
    err = fails("eval", "--checkpoint", str(tmp_path / "m"), "--data", str(files / "data8"), "--out",
                str(tmp_path / "e"), "--seeds", "0", "--cases", "1", "--no-fid")
    assert "16 x 16" in err and "8 x 8" in err
    # channels: a converted folder without its tokenizer falls back to pixels (3 channels, not 4)
    assert _main(monkeypatch, capsys, "convert-nwm", str(ck), str(tmp_path / "bare"), "--image-size", str(SIZE))[0] == 0
    err = fails("rollout", "--checkpoint", str(tmp_path / "bare"), "--data", str(files / "data"), *roll)
    assert "4-channel" in err and "3-channel" in err and "--vae-path" in err
    # the VAE's latent does not fit the model at this image size
    err = fails("convert-nwm", str(ck), str(tmp_path / "x"), "--vae-path", str(vae), "--image-size", "24")
    assert "8 x 8" in err and "12 x 12" in err
    # camera: the one recorded in config.json vs the dataset's
    from drnwm.data.gnm import GNMDataset

    cam = GNMDataset(files / "data").camera.to_dict()
    cfg_path = tmp_path / "m" / "config.json"
    config = json.loads(cfg_path.read_text())
    config["dataset"]["camera"] = {**cam, "fx": cam["fx"] * 2, "fy": cam["fy"] * 2}
    cfg_path.write_text(json.dumps(config))
    err = fails("plan", "--checkpoint", str(tmp_path / "m"), "--data", str(files / "data"), "--cases", "1",
                "--cost", "pixel", "--out", str(tmp_path / "p"))
    assert "another camera" in err and f"fx {cam['fx'] * 2:.4g}" in err and f"fx {cam['fx']:.4g}" in err
    # a CDiT NWM's code cannot hold is refused by --to-nwm, naming the setting
    from drnwm.models import save_pretrained

    save_pretrained(CDiT(cdit_config("CDiT-micro", concat_context=True)), tmp_path / "concat")
    err = fails("convert-nwm", "--to-nwm", str(tmp_path / "concat"), str(tmp_path / "c.pth.tar"))
    assert "concat_context" in err
