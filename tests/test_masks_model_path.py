"""The epipolar masks end to end inside AC-DiT: M_past reaches the past cross-attention (PA) and
M_fut the future cross-attention (FA), not the other way round; a masked-out token of the geometry
frame cannot change a goal token's cross-attention output; the component switches change a rollout
once the zero-initialised gates are open."""

from __future__ import annotations

import pytest
import torch

from drnwm import models
from rollout_cases import arc_case

G = 4            # token grid 4 x 4 (input 8, patch 2)
L = G * G


def _model(seed=0, future_bias_key=True):
    cfg = models.cdit_config("CDiT-micro", input_size=8, in_channels=4)
    m = models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=2, future_bias_key=future_bias_key))
    torch.manual_seed(seed)
    with torch.no_grad():  # random weights everywhere, gates included (zero gates hide the branches)
        for p in m.parameters():
            p.normal_(0, 0.1)
    return m.eval()


def _inputs(B=1, K=2, N=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(x=r(B, K, 4, 8, 8), t=torch.full((B,), 500), actions=r(B, K, 3), rel_t=r(B, K), context=r(B, N, 4, 8, 8),
                future=r(B, 4, 8, 8), actions_inv=r(B, K, 3), rel_t_future=r(B, K))


def _perturb_token(frames: torch.Tensor, token: int) -> torch.Tensor:
    """frames (..., C, 8, 8) -> a copy with the 2 x 2 latent patch of `token` changed."""
    out = frames.clone()
    r, c = divmod(token, G)
    out[..., 2 * r:2 * r + 2, 2 * c:2 * c + 2] += 3.0
    return out


def _attn_outputs(model, inp, mask_past, mask_future):
    """Outputs of block 0's PA (cttn) and FA (fttn) modules: (B*K, L, D) each."""
    seen = {}
    b = model.blocks[0]
    hooks = [b.cttn.register_forward_hook(lambda m, a, o: seen.__setitem__("pa", o)),
             b.fttn.register_forward_hook(lambda m, a, o: seen.__setitem__("fa", o))]
    try:
        with torch.no_grad():
            model(inp["x"], inp["t"], inp["actions"], inp["rel_t"], inp["context"], future=inp["future"],
                  actions_inv=inp["actions_inv"], rel_t_future=inp["rel_t_future"], mask_past=mask_past,
                  mask_future=mask_future)
    finally:
        for h in hooks:
            h.remove()
    return seen["pa"], seen["fa"]


@pytest.mark.parametrize("future_bias_key", [True, False])
def test_mask_past_reaches_pa_and_mask_future_reaches_fa(future_bias_key):
    """M_past forbids goal token q to see token j of the last context frame, M_fut forbids it token
    j2 of the anchor (j != j2). Perturbing a forbidden key leaves q's output exactly unchanged, a
    permitted one changes it. Swapping M_past and M_fut anywhere in the model fails this test. The
    same holds for an FA without its bias key (`future_bias_key=False`, whose mask has L keys)."""
    model, inp = _model(future_bias_key=future_bias_key), _inputs()
    assert (model.blocks[0].fttn.bias_k is None) == (not future_bias_key)
    q, j, j2 = 5, 6, 9
    M_past = torch.ones(1, 2, L, L, dtype=torch.bool)
    M_fut = torch.ones(1, 2, L, L, dtype=torch.bool)
    M_past[..., j, q] = False   # rows = source tokens, columns = goal tokens
    M_fut[..., j2, q] = False
    assert not torch.equal(M_past, M_fut)
    pa0, fa0 = _attn_outputs(model, inp, M_past, M_fut)

    def run(**changed):
        return _attn_outputs(model, {**inp, **changed}, M_past, M_fut)

    ctx = inp["context"]
    pa_j, _ = run(context=torch.cat([ctx[:, :-1], _perturb_token(ctx[:, -1:], j)], 1))
    pa_j2, _ = run(context=torch.cat([ctx[:, :-1], _perturb_token(ctx[:, -1:], j2)], 1))
    _, fa_j2 = run(future=_perturb_token(inp["future"], j2))
    _, fa_j = run(future=_perturb_token(inp["future"], j))
    # masked-out geometry-frame token: the goal token's cross-attention output is unchanged
    assert torch.equal(pa_j[:, q], pa0[:, q]) and torch.equal(fa_j2[:, q], fa0[:, q])
    # the token each mask permits does reach q
    assert (pa_j2[:, q] - pa0[:, q]).abs().max() > 1e-4 and (fa_j[:, q] - fa0[:, q]).abs().max() > 1e-4
    # other goal tokens are not masked: the forbidden perturbation reaches them
    assert (pa_j[:, q + 1] - pa0[:, q + 1]).abs().max() > 1e-4


def test_older_context_frames_stay_open_under_m_past():
    """M_past constrains only the last context frame's keys (the geometry frame p)."""
    model, inp = _model(), _inputs()
    q, j = 5, 6
    M_past = torch.ones(1, 2, L, L, dtype=torch.bool)
    M_past[..., j, q] = False
    pa0, _ = _attn_outputs(model, inp, M_past, None)
    ctx = inp["context"]
    pa, _ = _attn_outputs(model, {**inp, "context": torch.cat([_perturb_token(ctx[:, :1], j), ctx[:, 1:]], 1)},
                          M_past, None)
    assert (pa[:, q] - pa0[:, q]).abs().max() > 1e-4


@pytest.fixture(scope="module")
def open_gate_acdit(tmp_path_factory):
    """A saved tiny AC-DiT with random weights and open (non-zero) FA / chunk gates and gamma_cond."""
    from drnwm.models import save_pretrained

    cfg = models.cdit_config("CDiT-micro", input_size=8, in_channels=3)
    m = models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=3))
    torch.manual_seed(0)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.05)
        for b in m.blocks:
            b.gate_fut.fill_(0.5)
            b.gate_chunk.fill_(0.5)
        m.gamma_cond.fill_(0.5)
    assert all(all(v) if isinstance(v, list) else v for v in m.active_branches().values())
    out = tmp_path_factory.mktemp("acdit") / "open"
    save_pretrained(m, out, extra_config={"tokenizer": {"name": "pixel", "space_to_depth": 1}, "image_size": 8,
                                          "metric_waypoint_spacing": 0.25})
    return out


def _case():
    return arc_case(8)


def test_ablation_switches_change_an_anchor_rollout_when_the_gates_are_open(open_gate_acdit, monkeypatch):
    """Each of use_future / use_mask / use_chunk_attn = False changes the frames of an anchor rollout
    of an AC-DiT whose gates are open (masks: identity masks, so that they restrict attention)."""
    import drnwm.rollout.inference_masks as im
    from drnwm.geometry.camera import Camera
    from drnwm.rollout.factory import load_world_model
    from drnwm.rollout.rollout import rollout

    def identity_masks(world_model, reqs):
        eye = torch.eye(L, dtype=torch.bool).expand(len(reqs), reqs[0].num_targets, L, L).clone()
        return eye, eye

    monkeypatch.setattr(im, "chunk_masks_from_poses", identity_masks)
    cam = Camera.from_fov(8, 8, 90.0)

    def frames(**switches):
        wm = load_world_model(open_gate_acdit, sampler="ddim", steps=2, **switches)
        wm.camera, wm.use_masks = cam, switches.get("use_mask", True)
        return rollout(wm, _case(), "anchor", 8, chunk_context="anchors", seed=0).frames

    full = frames()
    assert torch.equal(full, frames())  # deterministic
    for switch in ("use_future", "use_mask", "use_chunk_attn"):
        other = frames(**{switch: False})
        assert (other - full).abs().max() > 1e-3, switch
