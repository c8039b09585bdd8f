"""The ray-embedding option of CDiT (a deviation, docs/models.md): each noisy target token gets the
embedding of its camera ray, as a Plucker line in the reference camera, computed from the action."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from drnwm.data.actions import nwm_action
from drnwm.errors import CheckpointError, ConfigError
from drnwm.geometry.camera import Camera, relative_camera_transform
from drnwm.models import CDiT, cdit_config
from drnwm.models.acdit import ACDiT
from drnwm.train.build import with_rays

CAMERA = Camera.from_fov(16, 16, 90.0, mount_height=0.5, mount_forward=0.1, pitch=0.1)
SPACING = 0.2


def _cfg(**kw):
    return cdit_config("CDiT-micro", input_size=8, in_channels=3, concat_context=True, learn_sigma=False, **kw)


def _rays_cfg():
    return _cfg(ray_embedding=True, ray_camera=CAMERA.to_dict(), ray_spacing=SPACING)


def _inputs(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x, ctx = torch.randn(B, 3, 8, 8, generator=g), torch.randn(B, 4, 3, 8, 8, generator=g)
    return x, torch.tensor([700, 300]), ctx, torch.tensor([4.0, 2.0])


def test_the_plucker_line_of_each_token_holds_the_target_pixels_points_in_the_reference_camera():
    model = CDiT(_rays_cfg())
    rel = torch.tensor([[0.4, 0.1, 0.3], [-0.1, -0.2, -0.5]], dtype=torch.float64)
    lines = model.ray_embedder.plucker(nwm_action(rel, SPACING).float())  # (B, L, 6)
    d, m = lines[..., :3].double(), lines[..., 3:].double()
    T = relative_camera_transform(rel, torch.zeros_like(rel), CAMERA)  # target camera -> reference camera
    rays = model.ray_embedder.rays.double()
    for depth in (0.5, 3.0):  # two points on each token's ray, at different depths
        p = torch.einsum("bij,lj->bli", T[:, :3, :3], rays * depth) + T[:, None, :3, 3]
        assert torch.allclose(torch.cross(p, d, dim=-1), m, atol=1e-5)  # p on the line (d, m)
    assert torch.allclose(d.norm(dim=-1), torch.ones(()).double(), atol=1e-6)
    # the identity pose: the target's own rays, through the reference camera centre (moment 0)
    same = model.ray_embedder.plucker(nwm_action(torch.zeros(1, 3), SPACING))
    assert torch.allclose(same[0, :, :3], model.ray_embedder.rays, atol=1e-6)
    assert same[..., 3:].abs().max() < 1e-6


def test_rays_added_to_a_cdit_start_as_it_and_then_make_every_token_see_the_action():
    torch.manual_seed(0)
    base = CDiT(_cfg())
    for p in base.parameters():  # adaLN-zero makes an untrained model constant: give it weights
        torch.nn.init.normal_(p, std=0.1)
    model = with_rays(base, _rays_cfg())
    x, t, ctx, rel_t = _inputs()
    y = nwm_action(torch.tensor([[0.3, 0.0, 0.2], [0.3, 0.0, -0.2]]), SPACING)
    with torch.no_grad():
        assert torch.equal(model(x, t, y, ctx, rel_t), base(x, t, y, ctx, rel_t))  # zero-output init
        torch.nn.init.normal_(model.ray_embedder.mlp[2].weight, std=0.1)
        out = model(x, t, y, ctx, rel_t)
        assert (out - base(x, t, y, ctx, rel_t)).abs().mean() > 1e-3
        prepared = model.prepare(y, ctx, rel_t)
        assert torch.equal(model.step(x, t, prepared), out)  # the step-invariant term lives in `prepare`
    with pytest.raises(ValueError, match="pass the action"):
        model(x, t, None, ctx, rel_t)


def test_an_acdit_built_from_a_cdit_with_rays_keeps_them():
    torch.manual_seed(1)
    cdit = CDiT(_rays_cfg())
    torch.nn.init.normal_(cdit.ray_embedder.mlp[2].weight, std=0.1)
    acdit = ACDiT.from_cdit(cdit, chunk_size=2, use_mask=False)
    assert torch.equal(acdit.ray_embedder.mlp[2].weight, cdit.ray_embedder.mlp[2].weight)
    x, t, ctx, rel_t = _inputs()
    y = nwm_action(torch.tensor([[0.3, 0.0, 0.2], [0.1, 0.0, -0.2]]), SPACING)
    with torch.no_grad():  # no anchor: the AC-DiT's first frame is its CDiT's prediction
        out = acdit(x[:, None], t, y[:, None], rel_t[:, None], ctx)[:, 0]
        assert torch.allclose(out, cdit(x, t, y, ctx, rel_t), atol=1e-5)


def test_ray_embedding_needs_a_camera_and_a_spacing_and_only_a_cdit_takes_it():
    with pytest.raises(ConfigError, match="ray_camera"):
        _cfg(ray_embedding=True)
    with pytest.raises(ConfigError, match="ray_spacing"):
        _cfg(ray_embedding=True, ray_camera=CAMERA.to_dict(), ray_spacing=0.0)
    acdit = ACDiT.from_cdit(CDiT(_cfg()), chunk_size=2, use_mask=False)
    with pytest.raises(CheckpointError, match=r"plain CDiT \(got ACDiT\)"):
        with_rays(acdit, _rays_cfg())
    assert dataclasses.replace(_rays_cfg(), ray_embedding=False).ray_embedding is False


def test_a_run_with_ray_embedding_from_a_cdit_records_the_camera_and_rolls_out(tmp_path):
    """recipe.init from a CDiT without rays (the way the session-18 runs started): the camera and
    spacing come from the dataset into the model config, export keeps them, a rollout uses them, and
    a dataset whose camera differs is refused (or, unchecked, named in the notes)."""
    import json

    from test_train_common import REPO, tiny_dataset, tiny_overrides

    from drnwm.data.gnm import GNMDataset
    from drnwm.rollout.cases import load_case
    from drnwm.rollout.model import ModelWorldModel
    from drnwm.rollout.rollout import make_request
    from drnwm.rollout.schedule import RequestSpec
    from drnwm.train import export_checkpoint, load_config, train

    data = tiny_dataset(tmp_path / "ds")
    over = {"train.steps": 2, "train.ckpt_every": 2, "recipe.goal_range": 8, "recipe.end_margin": 8}
    base_cfg = load_config(REPO / "configs" / "synthetic-base-cdit.yaml", tiny_overrides(data, tmp_path / "a", **over))
    train(base_cfg)
    base = export_checkpoint(tmp_path / "a" / "checkpoint.pt", tmp_path / "base", dtype="fp32")
    cfg = load_config(REPO / "configs" / "synthetic-base-cdit.yaml", tiny_overrides(data, tmp_path / "b", **over, **{
        "model.ray_embedding": "true", "recipe.init": str(base)}))
    train(cfg)
    out = export_checkpoint(tmp_path / "b" / "checkpoint.pt", tmp_path / "export", dtype="fp32")
    ds = GNMDataset(data)
    model_cfg = json.loads((out / "config.json").read_text())["model"]
    assert model_cfg["ray_embedding"] and model_cfg["ray_camera"] == ds.camera.to_dict()
    assert model_cfg["ray_spacing"] == ds.config.metric_waypoint_spacing
    wm = ModelWorldModel.from_pretrained(out, steps=2, spacing=ds.config.metric_waypoint_spacing, camera=ds.camera)
    case = load_case(ds, "traj_0", 5, horizon=2)
    frames = {j: case.context[j + 3] for j in range(-3, 1)}
    (pred,) = wm.generate([make_request(case, frames, RequestSpec(targets=(1, 2), context=(-3, -2, -1, 0)))])
    assert pred.shape == (2, 3, 16, 16) and torch.isfinite(pred).all()
    other = dataclasses.replace(ds.camera, fx=ds.camera.fx * 1.5)
    with pytest.raises(ConfigError, match="another camera"):
        ModelWorldModel.from_pretrained(out, steps=2, spacing=ds.config.metric_waypoint_spacing, camera=other)
    unchecked = ModelWorldModel.from_pretrained(out, steps=2, spacing=ds.config.metric_waypoint_spacing, camera=other,
                                                check_camera=False)
    assert any("embeds the rays of the camera it was trained with" in n for n in unchecked.notes)

