"""`--fast` runs in the fastest dtype the hardware has: bf16 with native bf16 units, fp32 (with the
fast path's caching and kernels) elsewhere; the choice is in the world model's notes, and the fp32
branch gives the plain fp32 path's frames."""

from __future__ import annotations

import warnings

import pytest
import torch

import drnwm.fastpath.fast as fast_module
from drnwm import models
from drnwm.fastpath import FastModel, fastest_dtype
from drnwm.rollout.model import ModelWorldModel
from drnwm.rollout.rollout import rollout
from rollout_cases import arc_case


def _randomize(model, std=0.02, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model.eval()


def _world_models(kind: str, tmp_path):
    """(plain fp32, --fast) world models of one tiny random-weight CDiT or AC-DiT."""
    cfg = models.cdit_config("CDiT-micro", input_size=16, in_channels=3)
    net = models.CDiT(cfg) if kind == "cdit" else models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=3))
    models.save_pretrained(_randomize(net), tmp_path / kind, extra_config={
        "tokenizer": {"name": "pixel", "space_to_depth": 1}, "image_size": 16, "metric_waypoint_spacing": 0.25})
    return tuple(ModelWorldModel.from_pretrained(tmp_path / kind, sampler="ddim", steps=2, fast=fast)
                 for fast in (False, True))


@pytest.mark.parametrize("kind", ["cdit", "acdit"])
def test_fast_on_a_cpu_without_bf16_units_is_fp32_and_gives_the_plain_frames(kind, tmp_path, monkeypatch):
    monkeypatch.setattr(fast_module, "cpu_has_native_bf16", lambda: False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no slow-bf16 warning: bf16 is not chosen here
        plain, fast = _world_models(kind, tmp_path)
    assert isinstance(fast.model, FastModel) and fast.model.dtype == torch.float32
    assert any(n.startswith("fast inference path: fp32 (this CPU has no bf16 matrix instructions") for n in fast.notes)
    case = arc_case(16)
    for mode in ("ar", "anchor"):
        torch.testing.assert_close(rollout(fast, case, mode, 8, seed=3).frames,
                                   rollout(plain, case, mode, 8, seed=3).frames, atol=1e-5, rtol=1e-5)


def test_fast_with_native_bf16_is_bf16_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(fast_module, "cpu_has_native_bf16", lambda: True)
    _, fast = _world_models("cdit", tmp_path)
    assert fast.model.dtype == torch.bfloat16 and not fast.model.slow_bf16
    assert any(n.startswith("fast inference path: bf16 (this CPU has bf16 matrix instructions") for n in fast.notes)


@pytest.mark.parametrize("capability, dtype", [((9, 0), torch.bfloat16), ((8, 0), torch.bfloat16),
                                               ((7, 5), torch.float32)])
def test_cuda_choice_follows_the_compute_capability(monkeypatch, capability, dtype):
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    got, why = fastest_dtype("cuda")
    assert got == dtype and f"{capability[0]}.{capability[1]}" in why


def test_explicit_dtypes_are_kept_and_others_refused(monkeypatch):
    monkeypatch.setattr(fast_module, "cpu_has_native_bf16", lambda: True)
    net = models.CDiT(models.cdit_config("CDiT-micro"))
    assert FastModel(net, dtype=torch.float32).dtype_choice == "float32 (as asked)"
    with pytest.raises(ValueError, match="torch.dtype or 'auto'"):
        FastModel(net, dtype="fp16")
