"""Attacks on model files and configs: an NWM round trip that changes the model, a config whose
empty section resets its base's, conversions that write over their own inputs, a pixel model
exported as an NWM one, and torch's advice to load untrusted files unrestricted passed on to users.
Every test attacks one defect; each failed before its fix."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import pytest
import torch

from drnwm.errors import CheckpointError, ConfigError, MissingWeightsError
from drnwm.models import CDIT_CONFIGS, CDiT, cdit_config, from_pretrained, save_pretrained
from drnwm.models.cdit import CDiTConfig
from drnwm.models.checkpoint import infer_cdit_config, read_nwm_file, strip_prefix

SD_VAE = {"tokenizer": {"name": "sd-vae", "path": "sd-vae-ft-ema"}, "image_size": 16}
# Words of torch's advice to retry with the unrestricted unpickler.
ADVICE = ("weights_only", "weights only", "Re-running", "trusted source", "arbitrary code")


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


def _fails(monkeypatch, capsys, *args: str) -> str:
    code, out, err = _main(monkeypatch, capsys, *args)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, (code, out, err)
    return err


def _cdit(cfg: CDiTConfig, seed: int = 0) -> CDiT:
    torch.manual_seed(seed)
    model = CDiT(cfg)
    with torch.no_grad():  # non-zero everywhere (adaLN-zero would hide the attention)
        for p in model.parameters():
            p.normal_(0, 0.05)
    return model.eval()


def _inputs(cfg: CDiTConfig):
    g = torch.Generator().manual_seed(5)
    n, c = cfg.input_size, cfg.in_channels
    return (torch.randn(2, c, n, n, generator=g), torch.tensor([3, 700]), torch.randn(2, 3, generator=g),
            torch.randn(2, cfg.context_size, c, n, n, generator=g), torch.rand(2, generator=g))


def _round_trip(monkeypatch, capsys, tmp_path, cfg: CDiTConfig) -> None:
    """model folder -> `convert-nwm --to-nwm` -> `convert-nwm`: the same config, the same outputs."""
    model = _cdit(cfg)
    save_pretrained(model, tmp_path / "m", extra_config=SD_VAE)
    code, _, err = _main(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(tmp_path / "m"), str(tmp_path / "x.pth.tar"))
    assert code == 0, err
    code, _, err = _main(monkeypatch, capsys, "convert-nwm", str(tmp_path / "x.pth.tar"), str(tmp_path / "back"))
    assert code == 0, err
    back, _ = from_pretrained(tmp_path / "back")
    assert back.cfg == cfg
    with torch.no_grad():
        assert torch.equal(back(*_inputs(cfg)), model(*_inputs(cfg)))


# ------------------------------------------------------------------------------------------------
# S1: an NWM round trip keeps every architecture field

@pytest.mark.parametrize("fields", [
    dict(hidden_size=64, depth=2, num_heads=4),    # CDiT-micro's width and depth with 4 heads, not 2
    dict(hidden_size=128, depth=3, num_heads=8),   # no preset: heads were hidden / 64 = 2
    dict(hidden_size=96, depth=2, num_heads=3, mlp_ratio=2.5, context_size=2),
], ids=["micro-shaped-4-heads", "128-wide-8-heads", "96-wide-3-heads"])
def test_a_non_preset_cdit_survives_the_nwm_round_trip(fields, tmp_path, monkeypatch, capsys):
    cfg = CDiTConfig(input_size=8, in_channels=4, patch_size=2, **fields)
    _round_trip(monkeypatch, capsys, tmp_path, cfg)


@pytest.mark.parametrize("name", ["CDiT-micro", "CDiT-tiny", "CDiT-S/2"])
def test_small_presets_survive_the_nwm_round_trip(name, tmp_path, monkeypatch, capsys):
    _round_trip(monkeypatch, capsys, tmp_path, cdit_config(name, input_size=8, in_channels=4))


@pytest.mark.parametrize("name", sorted(CDIT_CONFIGS))
def test_every_preset_s_nwm_file_describes_it(name, tmp_path, monkeypatch):
    """The file --to-nwm writes for each preset at its full size (weights on the meta device: no
    memory) is read back as the same config."""
    import drnwm.models.nwm_convert as mcli

    cfg = cdit_config(name, in_channels=4)
    with torch.device("meta"):
        model = CDiT(cfg)
    monkeypatch.setattr(mcli, "from_pretrained", lambda d: (model, {"arch": "CDiT", **SD_VAE}))
    (tmp_path / "m").mkdir()
    mcli.export_nwm_checkpoint(tmp_path / "m", tmp_path / "x.pth.tar")
    ckpt = read_nwm_file(tmp_path / "x.pth.tar")
    assert ckpt["args"].model == name
    assert infer_cdit_config(strip_prefix(ckpt["ema"]), ckpt["args"]) == cfg
    # a file that records nothing (NWM's own) still gets the preset's head count from its shapes
    assert infer_cdit_config(strip_prefix(ckpt["ema"]), argparse.Namespace(model=name)) == cfg


def test_a_foreign_file_of_unknown_head_count_is_refused_naming_the_option(tmp_path, monkeypatch, capsys):
    """An NWM-layout file that records no head count: the head count is in no weight's shape, so
    a preset is used only where the shapes are that preset's; otherwise --num-heads is needed."""
    cfg = CDiTConfig(input_size=8, in_channels=4, patch_size=2, hidden_size=64, depth=2, num_heads=4)
    model = _cdit(cfg)
    sd = model.state_dict()
    # what an older --to-nwm wrote: CDiT-micro's shapes, but its args name no preset (was: 2 heads)
    old = argparse.Namespace(model="CDiT-custom (hidden 64, depth 2)", image_size=16, context_size=4)
    torch.save({"model": sd, "ema": sd, "args": old, "epoch": 0, "train_steps": 0}, tmp_path / "old.pth.tar")
    err = _fails(monkeypatch, capsys, "convert-nwm", str(tmp_path / "old.pth.tar"), str(tmp_path / "old"))
    assert "--num-heads" in err and "hidden 64" in err and not (tmp_path / "old").exists()
    # args naming a preset whose shapes the weights do not have (was: that preset's head count)
    wide = _cdit(dataclasses.replace(cfg, hidden_size=128, num_heads=8)).state_dict()
    torch.save({"ema": wide, "args": argparse.Namespace(model="CDiT-micro")}, tmp_path / "named.pth.tar")
    assert "--num-heads" in _fails(monkeypatch, capsys, "convert-nwm", str(tmp_path / "named.pth.tar"),
                                   str(tmp_path / "named"))
    # no args and shapes of no preset (was: hidden / 64 heads, or "pass arch=", no option of the command)
    for hidden, heads in ((128, 8), (96, 3)):
        state = _cdit(dataclasses.replace(cfg, hidden_size=hidden, num_heads=heads)).state_dict()
        torch.save({"ema": state}, tmp_path / "bare.pth.tar")
        assert "--num-heads" in _fails(monkeypatch, capsys, "convert-nwm", str(tmp_path / "bare.pth.tar"),
                                       str(tmp_path / "bare"))
    # told the head count, it converts to the model it was
    code, _, err = _main(monkeypatch, capsys, "convert-nwm", str(tmp_path / "old.pth.tar"), str(tmp_path / "ok"),
                         "--num-heads", "4")
    assert code == 0, err
    back, _ = from_pretrained(tmp_path / "ok")
    with torch.no_grad():
        assert back.cfg == cfg and torch.equal(back(*_inputs(cfg)), model(*_inputs(cfg)))
    # a file that records its config refuses options that contradict it
    save_pretrained(model, tmp_path / "m", extra_config=SD_VAE)
    assert _main(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(tmp_path / "m"), str(tmp_path / "x.pth.tar"))[0] == 0
    assert "num_heads" in _fails(monkeypatch, capsys, "convert-nwm", str(tmp_path / "x.pth.tar"), str(tmp_path / "y"),
                                 "--arch", "CDiT-micro")


def test_a_recorded_config_that_lies_about_the_weights_is_refused(tmp_path):
    from drnwm.models import load_nwm_checkpoint

    cfg = CDiTConfig(input_size=8, in_channels=4, patch_size=2, hidden_size=64, depth=2, num_heads=4)
    sd = _cdit(cfg).state_dict()
    for record, words in [({**cfg.to_dict(), "depth": 10**6}, ["depth"]),
                          ({**cfg.to_dict(), "num_heads": "4"}, ["num_heads", "wrong types"]),
                          ({**cfg.to_dict(), "evil": 1}, ["evil"]),
                          ("CDiT-micro", ["cdit_config"])]:
        torch.save({"ema": sd, "args": argparse.Namespace(model="x", cdit_config=record)}, tmp_path / "l.pth.tar")
        with pytest.raises(CheckpointError) as e:
            load_nwm_checkpoint(tmp_path / "l.pth.tar")
        assert all(w in str(e.value) for w in words), e.value


# ------------------------------------------------------------------------------------------------
# S2: an empty section of a child config changes nothing

def test_an_empty_child_section_keeps_the_base_section(tmp_path):
    from drnwm.train.config import load_config

    (tmp_path / "base.yaml").write_text("train:\n  steps: 700\n  batch_size: 4\n  out_dir: runs/mine\n"
                                        "optim:\n  lr: 0.01\n")
    # the child's keys commented out: YAML reads each section as null
    (tmp_path / "child.yaml").write_text("base: base.yaml\ntrain:\n  # steps: 9\noptim:\n  # lr: 0.5\n")
    child, base = load_config(tmp_path / "child.yaml"), load_config(tmp_path / "base.yaml")
    assert (child.train.steps, child.train.batch_size, child.train.out_dir, child.optim.lr) == (700, 4, "runs/mine", 0.01)
    assert child.to_dict() == base.to_dict()
    # a section that is not a mapping is an error naming the file and the section
    for text in ("base: base.yaml\ntrain: 5\n", "base: base.yaml\noptim: [0.5]\n", "train: steps\n"):
        (tmp_path / "bad.yaml").write_text(text)
        with pytest.raises(ConfigError, match=r"bad\.yaml.*must be a mapping"):
            load_config(tmp_path / "bad.yaml")


# ------------------------------------------------------------------------------------------------
# M: conversions never write over their inputs

def test_conversions_never_write_over_their_inputs(tmp_path, monkeypatch, capsys):
    cfg = cdit_config("CDiT-micro", input_size=8, in_channels=4)
    model = _cdit(cfg)
    vae = tmp_path / "vae"  # a tokenizer folder (diffusers layout: it has a config.json too)
    vae.mkdir()
    (vae / "config.json").write_text('{"_class_name": "AutoencoderKL"}')
    (vae / "diffusion_pytorch_model.safetensors").write_bytes(b"vae weights")
    m = tmp_path / "m"
    save_pretrained(model, m, extra_config={**SD_VAE, "tokenizer": {"name": "sd-vae", "path": str(vae)}})
    (tmp_path / "link").symlink_to(m / "config.json")
    before = {p: p.read_bytes() for p in [*m.iterdir(), *vae.iterdir()]}
    for out in (m / "model.safetensors", m / "config.json", m / "sub" / "x.pth.tar", tmp_path / "link",
                vae / "diffusion_pytorch_model.safetensors"):
        err = _fails(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(m), str(out))
        assert "inside" in err
    assert {p: p.read_bytes() for p in [*m.iterdir(), *vae.iterdir()]} == before and not (m / "sub").exists()

    # the other way: OUT_DIR's files are never the input, nor a tokenizer's / another folder's
    assert _main(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(m), str(tmp_path / "x.pth.tar"))[0] == 0
    d = tmp_path / "d"
    d.mkdir()
    (d / "model.safetensors").write_bytes((tmp_path / "x.pth.tar").read_bytes())  # an NWM file under that name
    assert "model.safetensors" in _fails(monkeypatch, capsys, "convert-nwm", str(d / "model.safetensors"), str(d))
    err = _fails(monkeypatch, capsys, "convert-nwm", str(tmp_path / "x.pth.tar"), str(vae))
    assert "config.json" in err
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "README.md").write_text("my notes\n")
    _fails(monkeypatch, capsys, "convert-nwm", str(tmp_path / "x.pth.tar"), str(notes))
    assert (notes / "README.md").read_text() == "my notes\n" and not (notes / "model.safetensors").exists()
    assert {p: p.read_bytes() for p in vae.iterdir()} == {p: b for p, b in before.items() if p.parent == vae}
    # converting again into a model folder replaces it, as asked
    for _ in range(2):
        assert _main(monkeypatch, capsys, "convert-nwm", str(tmp_path / "x.pth.tar"), str(tmp_path / "again"))[0] == 0


# ------------------------------------------------------------------------------------------------
# M: a model on pixels (or another tokenizer's latents) is no NWM model

def test_a_pixel_model_is_not_exported_in_nwm_s_layout(tmp_path, monkeypatch, capsys):
    cases = {
        "pixel": (cdit_config("CDiT-micro"), {"tokenizer": {"name": "pixel", "space_to_depth": 1}}),
        "pixel-s2d": (cdit_config("CDiT-micro", in_channels=12), {"tokenizer": {"name": "pixel", "space_to_depth": 2}}),
        "untold": (cdit_config("CDiT-micro"), {}),  # no tokenizer recorded: pixels
        "autoencoder": (cdit_config("CDiT-micro", in_channels=4), {"tokenizer": {"name": "autoencoder", "path": "tok"}}),
    }
    for name, (cfg, extra) in cases.items():
        save_pretrained(_cdit(cfg), tmp_path / name, extra_config=extra)
        err = _fails(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(tmp_path / name), str(tmp_path / f"{name}.pth.tar"))
        assert "SD-VAE" in err and f"{cfg.in_channels}-channel" in err, err
        assert not (tmp_path / f"{name}.pth.tar").exists()
    # an SD-VAE model, and an NWM checkpoint converted without --vae-path, still export
    for name, extra in (("sd", SD_VAE), ("converted", {})):
        save_pretrained(_cdit(cdit_config("CDiT-micro", in_channels=4)), tmp_path / name, extra_config=extra)
        code, _, err = _main(monkeypatch, capsys, "convert-nwm", "--to-nwm", str(tmp_path / name), str(tmp_path / "ok.pth.tar"))
        assert code == 0, err


# ------------------------------------------------------------------------------------------------
# M: torch's advice to load with weights_only=False never reaches a user

def _hostile(path):
    """A torch file referencing a global the weights-only unpickler refuses (never called)."""
    torch.save({"version": 1, "model": {}, "state": os.getcwd}, path)
    return path


def _no_advice(text: str) -> None:
    assert not any(w.lower() in text.lower() for w in ADVICE), text


def test_torch_s_unsafe_advice_never_reaches_users(tmp_path, monkeypatch, capsys):
    from drnwm.train.checkpoint import load_checkpoint

    bad = _hostile(tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(bad)
    _no_advice(str(e.value))
    assert "posix.getcwd" in str(e.value) or "getcwd" in str(e.value)
    err = _fails(monkeypatch, capsys, "train", "export", str(bad), str(tmp_path / "exp"))
    _no_advice(err)
    (tmp_path / "garbage.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path / "garbage.pt")
    _no_advice(str(e.value))

    from drnwm.metrics.perceptual import _load_state_dict_file

    with pytest.raises(MissingWeightsError) as e:
        _load_state_dict_file(_hostile(tmp_path / "alex.pth"))
    _no_advice(str(e.value))

    pytest.importorskip("kornia")
    from drnwm.matching.loftr import LoFTRMatcher

    with pytest.raises(MissingWeightsError) as e:
        LoFTRMatcher(_hostile(tmp_path / "loftr.ckpt"))
    _no_advice(str(e.value))


def test_a_hostile_tokenizer_training_state_is_a_clean_error(tmp_path):
    from drnwm.data.testing import make_tiny_dataset
    from drnwm.tokenizers.decoder_finetune import finetune_decoder
    from drnwm.tokenizers.train import train_autoencoder

    data = tmp_path / "data"
    make_tiny_dataset(data, n_traj=3, length=6, size=(16, 16),
                      splits={"train": ["traj_0", "traj_1"], "val": ["traj_2"], "test": ["traj_2"]})
    kw = dict(batch_size=4, progress=False, log=lambda *_: None)
    tok = tmp_path / "tok"
    train_autoencoder(data, tok, steps=1, latent_channels=4, widths=(16, 16), space_to_depth=2, **kw)
    (tmp_path / "ae").mkdir()
    _hostile(tmp_path / "ae" / "train_state.pt")
    with pytest.raises(CheckpointError) as e:
        train_autoencoder(data, tmp_path / "ae", steps=1, latent_channels=4, widths=(16, 16), space_to_depth=2, **kw)
    _no_advice(str(e.value))
    (tmp_path / "ft").mkdir()
    _hostile(tmp_path / "ft" / "finetune_state.pt")
    with pytest.raises(CheckpointError) as e:
        finetune_decoder(tok, data, tmp_path / "ft", steps=1, disc_width=8, **kw)
    _no_advice(str(e.value))
