"""Model-backed rollouts with random-weight tiny CDiT / AC-DiT saved by save_pretrained (or the
shipped synthetic-base-cdit checkpoint): both modes run to 16 s, outputs are written,
and per-request seeding makes results independent of batching."""

import json
from pathlib import Path

import pytest
import torch

models = pytest.importorskip("drnwm.models")
pytest.importorskip("drnwm.diffusion")
pytest.importorskip("drnwm.tokenizers")

from drnwm.geometry.se2 import se2_compose  # noqa: E402
from drnwm.rollout.api import RolloutCase  # noqa: E402
from drnwm.rollout.model import ModelWorldModel  # noqa: E402
from drnwm.rollout.rollout import build_schedule, rollout, rollout_batch  # noqa: E402

SIZE = 8
SHIPPED = Path(__file__).resolve().parents[1] / "src" / "drnwm" / "assets" / "checkpoints"


def _save(tmp_path, arch):
    cfg = models.cdit_config("CDiT-micro", input_size=SIZE, in_channels=3)
    model = models.CDiT(cfg) if arch == "cdit" else models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=3))
    torch.manual_seed(0)
    with torch.no_grad():  # random weights everywhere (zero-init gates would make outputs trivial)
        for p in model.parameters():
            p.normal_(0, 0.02)
    out = tmp_path / arch
    models.save_pretrained(model, out, extra_config={"tokenizer": {"name": "pixel", "space_to_depth": 1},
                                                     "image_size": SIZE, "metric_waypoint_spacing": 0.25})
    return out


def _case(horizon=64, case_id=0):
    step = torch.tensor([0.1, 0.0, 0.05], dtype=torch.float64)
    poses = [torch.tensor([0.0, 0.0, 0.1 * case_id], dtype=torch.float64)]
    for _ in range(3 + horizon):
        poses.append(se2_compose(poses[-1], step))
    poses = torch.stack(poses)
    g = torch.Generator().manual_seed(case_id)
    ctx = torch.rand(4, 3, SIZE, SIZE, generator=g) * 2 - 1
    return RolloutCase(ctx, poses[:4], poses[4:], traj=f"t{case_id}", time=3, case_id=case_id)


@pytest.mark.parametrize("arch", ["cdit", "acdit"])
@pytest.mark.parametrize("mode,chunk", [("ar", "rolling"), ("anchor", "rolling"), ("anchor", "anchors")])
def test_model_rollouts_run_to_16s(tmp_path, arch, mode, chunk):
    wm = ModelWorldModel.from_pretrained(_save(tmp_path, arch), sampler="ddim", steps=2)
    assert wm.supports_future == (arch == "acdit")
    res = rollout(wm, _case(), mode, 64, chunk_context=chunk, seed=3)
    assert res.frames.shape == (64, 3, SIZE, SIZE) and res.indices == list(range(1, 65))
    assert torch.isfinite(res.frames).all() and res.frames.abs().max() <= 1


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])  # DDPM draws noise at every step: per sample too
@pytest.mark.parametrize("mode", ["anchor", "ar"])
def test_batching_does_not_change_results(tmp_path, sampler, mode):
    wm = ModelWorldModel.from_pretrained(_save(tmp_path, "acdit"), sampler=sampler, steps=2)
    cases = [_case(16, i) for i in range(2)]
    sched = build_schedule(mode, 16, chunk_context="anchors")
    together = rollout_batch(wm, cases, sched, seed=1)
    alone = [rollout_batch(wm, [c], sched, seed=1)[0] for c in cases]
    for a, b in zip(together, alone):
        assert torch.allclose(a.frames, b.frames, atol=1e-5)
    other_seed = rollout_batch(wm, cases[:1], sched, seed=2)[0]
    assert not torch.allclose(other_seed.frames, alone[0].frames)


@pytest.mark.parametrize("name", ["synthetic-base-cdit"])
def test_shipped_checkpoints_roll_out(name):
    path = SHIPPED / name
    if not (path / "model.safetensors").is_file():
        pytest.skip(f"{path} not shipped yet")
    wm = ModelWorldModel.from_pretrained(path, sampler="ddim", steps=2)
    s = wm.image_size[0]
    case = _case()
    case.context = torch.zeros(4, 3, s, s)
    for mode in ("ar", "anchor"):
        res = rollout(wm, case, mode, 64, chunk_context="anchors")
        assert res.frames.shape == (64, 3, s, s)


def test_inference_masks_use_the_checkpoints_mask_settings(tmp_path, monkeypatch):
    """A checkpoint trained with line masks and its own gating thresholds gets the same settings at
    inference (only image size and grid come from the model); a bad section falls back with a note."""
    from types import SimpleNamespace

    import drnwm.masks.chunk as masks_pkg
    from drnwm.rollout.inference_masks import chunk_masks_from_poses

    path = _save(tmp_path, "acdit")
    import json

    cfg = json.loads((path / "config.json").read_text())
    cfg["masks"] = {"variant": "line", "n_min": 4, "n_sat": 9, "tau_rel": 0.3, "alpha": 0.5, "source": "poses"}
    (path / "config.json").write_text(json.dumps(cfg))
    wm = ModelWorldModel.from_pretrained(path, sampler="ddim", steps=2)
    assert (wm.mask_config.variant, wm.mask_config.n_min, wm.mask_config.n_sat) == ("line", 4, 9)

    seen = []

    def fake_build(*a, cfg=None, **k):
        seen.append(cfg)
        return SimpleNamespace(M_past=torch.ones(16, 16, dtype=torch.bool), M_fut=torch.ones(16, 16, dtype=torch.bool),
                               reliability=0.0, gated=True)

    monkeypatch.setattr(masks_pkg, "build_triplet_masks", fake_build)
    matcher = SimpleNamespace(match=lambda a, b: (torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0)))
    fake_wm = SimpleNamespace(model=wm.model, image_size=(SIZE, SIZE), matcher=matcher, camera=object(),
                              mask_config=wm.mask_config, device=torch.device("cpu"))
    pose = torch.zeros(3, dtype=torch.float64)
    req = SimpleNamespace(context_poses=pose.expand(4, 3), target_poses=pose.expand(2, 3), future_pose=pose,
                          context=torch.zeros(4, 3, SIZE, SIZE), future=torch.zeros(3, SIZE, SIZE), num_targets=2,
                          meta={})
    mp, mf = chunk_masks_from_poses(fake_wm, [req])
    assert mp.shape == (1, 2, 16, 16) and len(seen) == 2
    assert seen[0].variant == "line" and seen[0].tau_rel == 0.3 and seen[0].image_size == (SIZE, SIZE)
    assert seen[0].grid == (4, 4)  # CDiT-micro at 8 px, patch 2

    cfg["masks"] = {"variant": "bogus"}
    (path / "config.json").write_text(json.dumps(cfg))
    wm2 = ModelWorldModel.from_pretrained(path, sampler="ddim", steps=2)
    assert wm2.mask_config is None and any("mask settings not used" in n for n in wm2.notes)


def _shipped_folders():
    return sorted(p.name for p in SHIPPED.iterdir() if p.is_dir()) if SHIPPED.is_dir() else []


@pytest.mark.parametrize("name", _shipped_folders())
def test_every_shipped_checkpoint_is_complete_and_listed(name):
    """Each shipped folder loads, carries its tokenizer and a README with the commands that made
    it, and is listed in the checkpoints' index README."""
    path = SHIPPED / name
    wm = ModelWorldModel.from_pretrained(path, sampler="ddim", steps=1)
    assert wm.image_size == (64, 64)
    readme = (path / "README.md").read_text()
    assert readme.startswith(f"# {name}\n") and "## Commands that produced it" in readme
    tok = json.loads((path / "config.json").read_text()).get("tokenizer", {})
    if tok.get("name") == "autoencoder":
        assert (path / tok["path"] / "diffusion_pytorch_model.safetensors").is_file()
    assert f"| {name} |" in (SHIPPED / "README.md").read_text()
