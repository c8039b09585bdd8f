"""NWM-format checkpoint import (safe), save_pretrained / from_pretrained, `drnwm convert-nwm`."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import torch
from typer.testing import CliRunner

from drnwm.errors import CheckpointError
from drnwm.models import ACDiT, CDiT, cdit_config, from_pretrained, load_nwm_checkpoint, save_pretrained
from drnwm.models.checkpoint import infer_cdit_config

CFG = cdit_config("CDiT-micro")


def _random_cdit(seed=0):
    torch.manual_seed(seed)
    model = CDiT(CFG)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05)
    return model.eval()


def write_nwm_checkpoint(path, model, ema, compiled=False):
    """A checkpoint in NWM's layout: model, ema, opt (AdamW state), args (Namespace), epoch, steps."""
    opt = torch.optim.AdamW(model.parameters(), lr=8e-5, weight_decay=0)
    model(*_inputs()).square().mean().backward()
    opt.step()
    prefix = "_orig_mod." if compiled else ""
    ckpt = {"model": {prefix + k: v for k, v in model.state_dict().items()},
            "ema": {prefix + k: v for k, v in ema.state_dict().items()},
            "opt": opt.state_dict(), "args": argparse.Namespace(model="CDiT-micro", lr=8e-5, config="x.yaml"),
            "epoch": 3, "train_steps": 1234}
    torch.save(ckpt, path)
    return ckpt


def _inputs():
    g = torch.Generator().manual_seed(5)
    return (torch.randn(2, 3, 8, 8, generator=g), torch.tensor([3, 700]), torch.randn(2, 3, generator=g),
            torch.randn(2, 4, 3, 8, 8, generator=g), torch.rand(2, generator=g))


@pytest.mark.parametrize("compiled", [False, True])
def test_nwm_checkpoint_reproduces_outputs(tmp_path, compiled):
    model, ema = _random_cdit(0), _random_cdit(1)
    path = tmp_path / "cdit_micro_1234.pth.tar"
    with torch.no_grad():
        want_ema = ema(*_inputs())
    write_nwm_checkpoint(path, model, ema, compiled)
    with torch.no_grad():
        want_model = model(*_inputs())
    loaded = load_nwm_checkpoint(path)  # arch inferred from shapes
    assert loaded.cfg == CFG
    with torch.no_grad():
        torch.testing.assert_close(loaded(*_inputs()), want_ema, rtol=0, atol=0)
        torch.testing.assert_close(load_nwm_checkpoint(path, which="model", arch="CDiT-micro")(*_inputs()),
                                   want_model, rtol=0, atol=0)


def test_infer_config_presets_on_meta():
    for name in ["CDiT-S/2", "CDiT-XL/2"]:
        with torch.device("meta"):
            sd = CDiT(name).state_dict()
        assert infer_cdit_config(sd) == cdit_config(name)


def test_mismatched_checkpoints_raise_clearly(tmp_path):
    ema = _random_cdit(1)
    sd = dict(ema.state_dict())
    bad_shape = dict(sd, **{"blocks.0.cttn.bias_k": torch.zeros(1, 1, 32)})
    torch.save({"ema": bad_shape}, tmp_path / "a.pth.tar")
    with pytest.raises(CheckpointError, match=r"blocks\.0\.cttn\.bias_k"):
        load_nwm_checkpoint(tmp_path / "a.pth.tar", arch="CDiT-micro")
    missing = {k: v for k, v in sd.items() if k != "blocks.1.mlp.fc2.bias"}
    missing["extra.weight"] = torch.zeros(1)
    torch.save({"ema": missing}, tmp_path / "b.pth.tar")
    with pytest.raises(CheckpointError, match=r"missing keys \[blocks\.1\.mlp\.fc2\.bias\].*extra\.weight"):
        load_nwm_checkpoint(tmp_path / "b.pth.tar", arch="CDiT-micro")
    with pytest.raises(CheckpointError, match="no 'ema'"):
        torch.save({"model": sd}, tmp_path / "c.pth.tar")
        load_nwm_checkpoint(tmp_path / "c.pth.tar")
    with pytest.raises(CheckpointError, match="not found"):
        load_nwm_checkpoint(tmp_path / "nope.pth.tar")


@dataclasses.dataclass
class Payload:  # any global outside the allowlist
    cmd: str = "echo pwned"


def test_disallowed_global_is_refused(tmp_path):
    path = tmp_path / "evil.pth.tar"
    torch.save({"ema": _random_cdit().state_dict(), "args": Payload()}, path)
    with pytest.raises(CheckpointError, match="Payload"):
        load_nwm_checkpoint(path)


def test_save_and_from_pretrained_roundtrip(tmp_path):
    cdit = _random_cdit(2)
    save_pretrained(cdit, tmp_path / "cdit", extra_config={"tokenizer": {"name": "pixel"}})
    back, config = from_pretrained(tmp_path / "cdit")
    assert config["arch"] == "CDiT" and config["tokenizer"] == {"name": "pixel"}
    with torch.no_grad():
        torch.testing.assert_close(back(*_inputs()), cdit(*_inputs()))
    ac = ACDiT.from_cdit(cdit, chunk_size=4)
    save_pretrained(ac, tmp_path / "ac")
    back_ac, config = from_pretrained(tmp_path / "ac")
    assert isinstance(back_ac, ACDiT) and back_ac.ac_cfg == ac.ac_cfg and config["model"]["chunk_size"] == 4
    with pytest.raises(CheckpointError, match="reserved"):
        save_pretrained(cdit, tmp_path / "x", extra_config={"arch": "nope"})
    with pytest.raises(CheckpointError, match="not found"):
        from_pretrained(tmp_path / "empty")


def test_convert_nwm_cli(tmp_path):
    from drnwm.cli import build_app

    model, ema = _random_cdit(0), _random_cdit(1)
    write_nwm_checkpoint(tmp_path / "ck.pth.tar", model, ema)
    result = CliRunner().invoke(build_app(), ["convert-nwm", str(tmp_path / "ck.pth.tar"), str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    back, config = from_pretrained(tmp_path / "out")
    assert config["source"]["which"] == "ema"
    with torch.no_grad():
        torch.testing.assert_close(back(*_inputs()), ema(*_inputs()))


def test_config_value_reads_settings_by_path():
    from drnwm.models.checkpoint import config_value

    exported = {"tokenizer": {"name": "pixel"}, "dataset": {"image_size": 64, "metric_waypoint_spacing": 0.137},
                "training": {"config": {"data": {"image_size": 32}, "tokenizer": {"name": "sd-vae"}}}}
    assert config_value(exported, "image_size") == 64 and config_value(exported, "metric_waypoint_spacing") == 0.137
    assert config_value(exported, "tokenizer") == {"name": "pixel"}
    assert config_value({"image_size": 16, "dataset": {"image_size": 64}}, "image_size") == 16  # top level first
    # not a search: a value only inside the stored training config is not the checkpoint's
    assert config_value({"training": {"config": {"data": {"image_size": 32}}}}, "image_size") is None
    assert config_value({"dataset": {"image_size": None}}, "image_size", 224) == 224
    assert config_value(exported, "training.config.data.image_size") == 32
