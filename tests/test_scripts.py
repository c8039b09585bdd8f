"""The analysis scripts in scripts/ still run against the current package (smoke test on a tiny
world with random-weight checkpoints)."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def test_anchor_use_script_runs(tmp_path, monkeypatch, capsys):
    world = pytest.importorskip("drnwm.synthetic")
    from drnwm.models import ACDiT, ACDiTConfig, CDiT, cdit_config, save_pretrained

    data = tmp_path / "world"
    world.generate_dataset(data, trajectories=2, frames=40, size=16, seed=0, test_fraction=0.5, progress=False)
    cfg = cdit_config("CDiT-micro", input_size=16, in_channels=3, patch_size=4)
    extra = {"tokenizer": {"name": "pixel"}, "dataset": {"image_size": 16}}
    torch.manual_seed(0)
    save_pretrained(CDiT(cfg), tmp_path / "cdit", extra)
    save_pretrained(ACDiT(ACDiTConfig(cdit=cfg)), tmp_path / "acdit", extra)
    monkeypatch.setattr(sys, "argv", ["anchor_use.py", "--data", str(data), "--acdit", str(tmp_path / "acdit"),
                                      "--cdit", str(tmp_path / "cdit"), "--samples", "4"])
    runpy.run_path(str(ROOT / "scripts" / "anchor_use.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "acdit (swapped anchor)" in out and "paired: acdit (no future anchor) minus anchor" in out
