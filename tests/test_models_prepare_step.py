"""The models own one denoising step: forward == step(prepare(cond)) to the bit (masks, gates,
concatenation), the fast path calls the model's prepare once per conditioning and its step per
diffusion step, and a seeded rollout gives the frames recorded with the code before the
prepare/step split (commit 70bd54a, which had FastModel's own copy of ACDiT.forward)."""

from __future__ import annotations

import pytest
import torch

from drnwm import models
from drnwm.diffusion import make_sampler
from drnwm.fastpath import FastModel
from drnwm.rollout.model import ModelWorldModel
from drnwm.rollout.rollout import rollout
from drnwm.tokenizers import build_tokenizer

from rollout_cases import arc_case
from test_inference import MICRO, _call_acdit, _call_cdit, acdit_inputs, cdit_inputs, randomize

# Recorded at 70bd54a (x0 prediction keeps the random-weight frames off the [-1, 1] clip):
# per frame and channel means, and every 193rd value of the (8, 3, 16, 16) frames.
PINNED = {
    ("acdit", "anchor"): (
        [-0.019896, 0.049265, -0.050345, -0.001792, 0.039267, -0.031672, -0.000843, 0.049323, -0.033269, -0.0053,
         0.051132, -0.03279, -0.013564, 0.058804, -0.047311, -8.9e-05, 0.050529, -0.031263, -0.017807, 0.047589,
         -0.028266, 0.002248, 0.056596, -0.037767],
        [-0.108362, -0.134842, 0.0691, -0.191553, 0.066723, -0.0107, 0.038187, -0.059885, 0.040521, -0.054069,
         0.189559, 0.010519, 0.030542, 0.154014, 0.240105, -0.176157, -0.1637, -0.357494, -0.188302, -0.007913,
         -0.014019, -0.067679, 0.196827, 0.03297, 0.124077, 0.013167, 0.323825, -0.09724, 0.29444, -0.088553,
         0.124365, 0.068122]),
    ("acdit", "ar"): (
        [0.004464, 0.057366, -0.032846, -0.000846, 0.054293, -0.037655, -0.011839, 0.050796, -0.046997, -0.004949,
         0.051219, -0.032847, -0.012279, 0.053107, -0.027582, -0.007741, 0.051431, -0.035866, -0.01379, 0.053506,
         -0.026487, 0.002656, 0.056657, -0.03784],
        [-0.11123, -0.074339, 0.187456, 0.035218, -0.070817, 0.018846, 0.174979, 0.163041, 0.030804, -0.019382,
         0.464358, -0.157867, 0.030493, 0.15404, 0.239732, -0.175266, 0.088854, -0.352184, 0.020589, -0.066357,
         -0.06278, -0.25043, -0.043798, 0.086264, -0.182858, -0.248981, -0.159322, -0.151304, 0.295337, -0.087656,
         0.124537, 0.06768]),
    ("cdit", "ar"): (
        [0.044909, 0.039616, -0.018886, 0.051638, 0.026825, -0.026046, 0.062077, 0.014707, -0.019839, 0.063909,
         0.026173, -0.012977, 0.055325, 0.031609, -0.00882, 0.059003, 0.020916, -0.0231, 0.060105, 0.042825,
         -0.034799, 0.044932, 0.028716, -0.009779],
        [0.193996, 0.199669, -0.085992, 0.288872, -0.049905, 0.00886, 0.263205, 0.060159, 0.118787, 0.161464,
         0.061783, 0.125479, -0.075281, -0.096181, 0.137359, 0.152516, 0.019522, -0.04238, -0.147095, 0.025267,
         0.272031, 0.114072, 0.063709, 0.02712, -0.0058, 0.094786, -0.026139, 0.123574, 0.052454, 0.161436,
         0.140866, -0.099885]),
}


def _pinned_setup():
    cfg = models.cdit_config("CDiT-micro", input_size=16, in_channels=3, learn_sigma=False)
    nets = {"acdit": randomize(models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=3)), std=0.02, seed=1),
            "cdit": randomize(models.CDiT(cfg), std=0.02, seed=2)}
    case = arc_case(16)
    return nets, case


def _world_model(net):
    return ModelWorldModel(net, build_tokenizer({"name": "pixel"}),
                           make_sampler("ddim", 3, clip_x0=1.0, prediction="x0"), spacing=0.25, image_size=(16, 16))


@pytest.fixture(scope="module")
def pinned():
    return _pinned_setup()


@pytest.mark.parametrize("name,mode", sorted(PINNED))
def test_seeded_rollout_gives_the_recorded_frames(pinned, name, mode):
    nets, case = pinned
    frames = rollout(_world_model(nets[name]), case, mode, 8, seed=3).frames
    assert frames.shape == (8, 3, 16, 16)
    means, sample = PINNED[(name, mode)]
    torch.testing.assert_close(frames.mean(dim=(2, 3)).flatten(), torch.tensor(means), atol=2e-6, rtol=0)
    torch.testing.assert_close(frames.flatten()[::193][:32], torch.tensor(sample), atol=2e-6, rtol=0)
    # the fp32 fast path with the model's own kernels rolls out the same frames to the bit
    wm = _world_model(nets[name])
    wm.model = FastModel(nets[name], dtype=torch.float32, fast_kernels=False)
    assert torch.equal(rollout(wm, case, mode, 8, seed=3).frames, frames)


def test_cdit_forward_is_step_of_prepare():
    cfg = models.cdit_config("CDiT-micro", concat_context=True)
    m = randomize(models.CDiT(cfg))
    d = cdit_inputs()
    L = cfg.num_patches
    mask = torch.rand(3, L, 4 * L + 1, generator=torch.Generator().manual_seed(4)) > 0.3
    with torch.no_grad():
        ref = _call_cdit(m, d, cross_mask=mask)
        prepared = m.prepare(d["y"], d["x_cond"], d["rel_t"], cross_mask=mask)
        assert torch.equal(m.step(d["x"], d["t"], prepared), ref)
        other_t = torch.full_like(d["t"], 7)  # the prepared conditioning serves every step
        assert torch.equal(m.step(d["x"], other_t, prepared), _call_cdit(m, {**d, "t": other_t}, cross_mask=mask))
    assert set(prepared) == {"ctx", "time", "act", "concat", "cross_mask"}


def test_acdit_forward_is_step_of_prepare_and_zero_branches_skip_exactly(acdit_random):
    d = acdit_inputs()
    cond = {k: v for k, v in d.items() if k not in ("x", "t")}
    with torch.no_grad():
        ref = _call_acdit(acdit_random, d)
        assert torch.equal(acdit_random.step(d["x"], d["t"], acdit_random.prepare(**cond)), ref)
    assert acdit_random.active_branches() == dict(fa=[True, True], ta=[True, True], inverse=True)
    base = models.ACDiT.from_cdit(randomize(models.CDiT(MICRO))).eval()  # new gates at zero
    br = base.active_branches()
    assert br == dict(fa=[False, False], ta=[False, False], inverse=False)
    with torch.no_grad():
        prepared = base.prepare(**cond, branches=br)
        assert prepared["inverse"] is None and not any(prepared["fa"]) and not any(prepared["ta"])
        assert torch.equal(base.step(d["x"], d["t"], prepared), _call_acdit(base, d))
        without = base.prepare(**{k: v for k, v in cond.items() if k != "future"})
        assert without["fut"] is None and not any(without["fa"])  # future=None: a CDiT


@pytest.fixture(scope="module")
def acdit_random():
    return randomize(models.ACDiT(MICRO))


def test_fast_model_prepares_once_per_conditioning_through_the_model(acdit_random, monkeypatch):
    fm = FastModel(acdit_random, dtype=torch.float32, fast_kernels=False)
    calls = []
    real = fm.model.prepare
    monkeypatch.setattr(fm.model, "prepare", lambda *a, **k: calls.append(k.get("K")) or real(*a, **k))
    d = acdit_inputs(B=2)
    cond = {k: v for k, v in d.items() if k not in ("x", "t")}
    sampler = make_sampler("ddim", 4)
    out = sampler.sample(lambda x, t: _call_acdit(fm, {**d, "x": x, "t": t}), d["x"])
    assert calls == [3]  # one prepare for the four steps, with the chunk length
    with torch.no_grad():
        plain = sampler.sample(lambda x, t: acdit_random(x, t, **cond), d["x"])
    assert torch.equal(out, plain)
    fm.ac_cfg = fm.ac_cfg.__class__(**{**fm.ac_cfg.__dict__, "use_chunk_attn": False})  # eval's switches
    assert fm.model.ac_cfg.use_chunk_attn is False and fm._cache is None
    _call_acdit(fm, d)
    assert calls == [3, 3] and not any(fm._cache["ta"])


SHIPPED = "synthetic-base-cdit"
SHIPPED_SHA256 = "d7bbf49092dec80fb97eb523acff6d7e4cb59efda763395f2e4378f5c97228b1"
# Recorded at 70bd54a with these weights: mean |output| and every 997th output value.
SHIPPED_OUT = (0.23027025, [-0.1161, -0.25175, -0.10815, -0.05602, -0.25827, -0.25761, -0.21116, -0.27697, 0.07859,
                            0.38285, -0.30324, -0.29984, 0.09934, 0.21822, -0.20048, -0.15133])


def test_shipped_checkpoint_loads_and_gives_the_recorded_output():
    import hashlib
    from pathlib import Path

    root = Path(models.__file__).parents[1] / "assets" / "checkpoints" / SHIPPED
    if hashlib.sha256((root / "model.safetensors").read_bytes()).hexdigest() != SHIPPED_SHA256:
        pytest.skip(f"{SHIPPED} was re-shipped: its recorded output no longer applies")
    m, _ = models.from_pretrained(root)
    c = m.eval().cfg
    g = torch.Generator().manual_seed(0)
    S, C, N = c.input_size, c.in_channels, c.context_size
    x, t = torch.randn(2, C, S, S, generator=g), torch.tensor([900, 200])
    y, ctx = torch.randn(2, 3, generator=g) * 0.3, torch.rand(2, N, C, S, S, generator=g) * 2 - 1
    with torch.no_grad():
        out = m(x, t, y, ctx, torch.tensor([1.0, 3.0]) / c.rel_t_scale)
    assert out.abs().mean().item() == pytest.approx(SHIPPED_OUT[0], abs=1e-6)
    torch.testing.assert_close(out.flatten()[::997][:16], torch.tensor(SHIPPED_OUT[1]), atol=1e-5, rtol=0)


def test_named_modulation_chunks_follow_nwm_order(acdit_random):
    block = acdit_random.blocks[0]
    c = torch.randn(2, MICRO.hidden_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        m = block.modulation(c)
        raw = block.adaLN_modulation(c).chunk(11, dim=-1)
    assert m._fields[:3] == ("shift_msa", "scale_msa", "gate_msa") and m._fields[7] == "gate_ca_x"
    assert all(torch.equal(a, b) for a, b in zip(m, raw))  # NWM's order: the PA gate is chunk 7
    # FA as a method beside PA: an open gate changes the output, a zero gate leaves x as it was
    x = torch.randn(2, MICRO.num_patches, MICRO.hidden_size, generator=torch.Generator().manual_seed(1))
    fut = torch.randn_like(x)
    with torch.no_grad():
        assert not torch.equal(block.future_cross_attention(x, c, fut), x)
        block_zero = models.ACDiT.from_cdit(randomize(models.CDiT(MICRO))).blocks[0]
        assert torch.equal(block_zero.future_cross_attention(x, c, fut), x)


def test_concat_future_starts_as_the_cdit_and_then_uses_the_anchor_pixel_aligned():
    """concat_future (deviation): a zero-initialised anchor patch embedder added to the chunk tokens.
    At init the AC-DiT is its CDiT's AC-DiT exactly; once trained (random weights here) the output
    depends on the anchor through it, the fast path matches, and the no-anchor ablation drops it."""
    from drnwm.models.acdit import ACDiTConfig

    cdit = randomize(models.CDiT(MICRO))
    plain = models.ACDiT.from_cdit(cdit).eval()
    cat = models.ACDiT.from_cdit(cdit, concat_future=True).eval()
    assert "future_concat_embedder.proj.weight" in cat.new_parameters()
    d = acdit_inputs()
    with torch.no_grad():
        assert torch.equal(_call_acdit(cat, d), _call_acdit(plain, d))
        randomize(cat.future_concat_embedder, seed=5)
        out = _call_acdit(cat, d)
        assert not torch.allclose(out, _call_acdit(plain, d), atol=1e-4)
        assert not torch.allclose(out, _call_acdit(cat, {**d, "future": d["future"].flip(0)}), atol=1e-4)
        cond = {k: v for k, v in d.items() if k not in ("x", "t")}
        assert torch.equal(cat.step(d["x"], d["t"], cat.prepare(**cond)), out)
        fm = FastModel(cat, dtype=torch.float32, fast_kernels=False)
        assert torch.equal(_call_acdit(fm, d), out)
        cat.ac_cfg = ACDiTConfig(cdit=cat.cfg, concat_future=True, use_future=False)
        no_anchor = cat.prepare(**cond)
        assert no_anchor["fut"] is None and no_anchor["concat"] is None
    assert ACDiTConfig.from_dict(cat.ac_cfg.to_dict()).concat_future
