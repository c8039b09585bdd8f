"""Model-backed rollouts with random-weight tiny CDiT / AC-DiT saved by save_pretrained (or the
shipped synthetic-tiny checkpoints when present): both modes run to 16 s, outputs are written,
and per-request seeding makes results independent of batching."""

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


def test_batching_does_not_change_results(tmp_path):
    wm = ModelWorldModel.from_pretrained(_save(tmp_path, "acdit"), sampler="ddim", steps=2)
    cases = [_case(16, i) for i in range(2)]
    sched = build_schedule("anchor", 16, chunk_context="anchors")
    together = rollout_batch(wm, cases, sched, seed=1)
    alone = [rollout_batch(wm, [c], sched, seed=1)[0] for c in cases]
    for a, b in zip(together, alone):
        assert torch.allclose(a.frames, b.frames, atol=1e-5)
    other_seed = rollout_batch(wm, cases[:1], sched, seed=2)[0]
    assert not torch.allclose(other_seed.frames, alone[0].frames)


@pytest.mark.parametrize("name", ["synthetic-tiny-cdit", "synthetic-tiny-acdit"])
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
