"""Fast inference path: fp32 reuse is exact, bf16 agrees to a stated tolerance, batched sampling
equals per-case sampling, the batch planner covers every item once, compile falls back."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from drnwm.diffusion import make_sampler
from drnwm.fastpath import FastModel, FastSampler, activation_bytes_per_sample, plan_batches, step_flops
from drnwm.models import ACDiT, CDiT, cdit_config
from rollout_cases import arc_case

MICRO = cdit_config("CDiT-micro")  # 3x8x8, 16 tokens, hidden 64, depth 2


def randomize(model: nn.Module, std: float = 0.05, seed: int = 1) -> nn.Module:
    """Random weights everywhere (NWM's init zeroes adaLN / output / the AC-DiT gates)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model.eval()


def cdit_inputs(B=3, S=8, seed=2):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(x=r(B, 3, S, S), t=torch.randint(0, 1000, (B,), generator=g), y=r(B, 3),
                x_cond=r(B, 4, 3, S, S), rel_t=torch.rand(B, generator=g))


def acdit_inputs(B=2, K=3, S=8, seed=3, masks=True):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    L = (S // 2) ** 2
    d = dict(x=r(B, K, 3, S, S), t=torch.randint(0, 1000, (B,), generator=g), actions=r(B, K, 3),
             rel_t=torch.rand(B, K, generator=g), context=r(B, 4, 3, S, S), future=r(B, 3, S, S),
             actions_inv=r(B, K, 3), rel_t_future=torch.rand(B, K, generator=g))
    if masks:
        d["mask_past"] = torch.rand(B, K, L, L, generator=g) > 0.5
        d["mask_future"] = torch.rand(B, K, L, L, generator=g) > 0.5
    return d


@pytest.fixture(scope="module")
def cdit():
    return randomize(CDiT(MICRO))


@pytest.fixture(scope="module")
def acdit():
    return randomize(ACDiT(MICRO))  # every gate non-zero: FA, TA and gamma_cond all active


def _call_cdit(m, d, **kw):
    return m(d["x"], d["t"], d["y"], d["x_cond"], d["rel_t"], **kw)


def _call_acdit(m, d):
    rest = {k: v for k, v in d.items() if k not in ("x", "t", "actions", "rel_t", "context")}
    return m(d["x"], d["t"], d["actions"], d["rel_t"], d["context"], **rest)


def rel_err(a, b):
    return ((a - b).pow(2).mean() / b.pow(2).mean()).sqrt().item()


def test_cached_context_is_exact_in_fp32(cdit):
    d = cdit_inputs()
    with torch.no_grad():
        ref = _call_cdit(cdit, d)
        tokens = cdit.embed_context(d["x_cond"])
        assert torch.equal(_call_cdit(cdit, d, context_tokens=tokens), ref)
    fm = FastModel(cdit, dtype=torch.float32, fast_kernels=False)  # the model's own attention code
    for t in (999, 500, 3):  # several steps reuse the cache: each equals the full forward
        d2 = {**d, "x": d["x"] + t / 1000, "t": torch.full_like(d["t"], t)}
        with torch.no_grad():
            full = _call_cdit(cdit, d2)
        assert torch.equal(_call_cdit(fm, d2), full)
    assert fm._cache is not None


def test_acdit_fast_fp32_exact_with_masks_and_gates(acdit):
    d = acdit_inputs()
    fm = FastModel(acdit, dtype=torch.float32)
    for t in (900, 10):
        d2 = {**d, "t": torch.full_like(d["t"], t)}
        with torch.no_grad():
            full = _call_acdit(acdit, d2)
        torch.testing.assert_close(_call_acdit(fm, d2), full, atol=1e-6, rtol=1e-5)


def test_zero_gate_skipping_is_exact():
    base = randomize(CDiT(MICRO))
    ac = ACDiT.from_cdit(base).eval()  # gates and gamma_cond at zero
    fm = FastModel(ac, dtype=torch.float32, fast_kernels=False)
    assert not any(fm.use_fa) and not any(fm.use_ta) and not fm.use_inverse_cond
    d = acdit_inputs()
    with torch.no_grad():
        assert torch.equal(_call_acdit(fm, d), _call_acdit(ac, d))


def test_cache_invalidated_when_conditioning_changes(cdit):
    fm = FastModel(cdit, dtype=torch.float32, fast_kernels=False)
    d = cdit_inputs()
    a = _call_cdit(fm, d)
    d["x_cond"].add_(1.0)  # in-place change: version bump must rebuild the cache
    with torch.no_grad():
        ref = _call_cdit(cdit, d)
    b = _call_cdit(fm, d)
    assert not torch.allclose(a, b)
    assert torch.equal(b, ref)


def test_bf16_agrees_with_fp32(cdit, acdit):
    """Stated tolerance: relative RMS error of the model output <= 2e-2 in bf16."""
    d = cdit_inputs()
    with torch.no_grad():
        ref = _call_cdit(cdit, d)
    out = _call_cdit(FastModel(cdit), d)
    assert out.dtype == torch.float32 and rel_err(out, ref) < 2e-2
    da = acdit_inputs()
    with torch.no_grad():
        ref_a = _call_acdit(acdit, da)
    out_a = _call_acdit(FastModel(acdit), da)
    assert out_a.dtype == torch.float32 and rel_err(out_a, ref_a) < 2e-2
    fm = FastModel(acdit)
    assert fm.model.blocks[0].mlp.fc1.weight.dtype == torch.bfloat16
    assert fm.model.t_embedder.mlp[0].weight.dtype == torch.float32  # kept fp32
    assert acdit.blocks[0].mlp.fc1.weight.dtype == torch.float32      # original untouched


def test_batched_sampling_equals_per_case(cdit, acdit):
    sampler = make_sampler("ddim", 4)
    d = cdit_inputs(B=5)
    cond = {k: d[k] for k in ("y", "x_cond", "rel_t")}
    noise = d["x"]
    fs = FastSampler(FastModel(cdit, dtype=torch.float32), sampler, max_batch=2)
    assert [s.stop - s.start for s in fs.batches(noise, cond)] == [2, 2, 1]
    batched = fs.sample(noise, **cond)
    singles = torch.cat([FastSampler(fs.model, sampler, max_batch=1).sample(
        noise[i:i + 1], **{k: v[i:i + 1] for k, v in cond.items()}) for i in range(5)])
    torch.testing.assert_close(batched, singles, atol=1e-5, rtol=1e-4)
    with torch.no_grad():  # and equals the plain sampler on the fp32 model
        plain = sampler.sample(lambda x, t: cdit(x, t, cond["y"], cond["x_cond"], cond["rel_t"]), noise)
    torch.testing.assert_close(batched, plain, atol=1e-5, rtol=1e-4)

    da = acdit_inputs(B=3)
    cond_a = {k: v for k, v in da.items() if k not in ("x", "t")}
    fa = FastSampler(FastModel(acdit, dtype=torch.float32), sampler, max_batch=2)
    batched_a = fa.sample(da["x"], **cond_a)
    single_a = torch.cat([FastSampler(fa.model, sampler, max_batch=1).sample(
        da["x"][i:i + 1], **{k: v[i:i + 1] for k, v in cond_a.items()}) for i in range(3)])
    torch.testing.assert_close(batched_a, single_a, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("n,per,budget,cap", [(0, 10, 100, None), (1, 10, 5, None), (17, 10, 45, None),
                                              (100, 3, 10 ** 9, 7), (9, 1, 9, None)])
def test_batch_planner_covers_every_item_once(n, per, budget, cap):
    slices = plan_batches(n, per, budget, cap)
    covered = [i for s in slices for i in range(n)[s]]
    assert covered == list(range(n))
    if n:
        limit = max(1, min(budget // per, cap or budget // per))
        assert max(s.stop - s.start for s in slices) <= limit
        sizes = [s.stop - s.start for s in slices]
        assert max(sizes) - min(sizes) <= 1


def test_memory_estimate_scales():
    a = activation_bytes_per_sample(MICRO, K=1)
    assert activation_bytes_per_sample(MICRO, K=3) == 3 * a
    assert activation_bytes_per_sample(MICRO, K=1, future=True, masked=True) > a
    assert activation_bytes_per_sample(MICRO, dtype=torch.float32) > a
    big = activation_bytes_per_sample(cdit_config("CDiT-S/2"))
    assert big > 50 * a


def test_flops_count_matches_matmul_layers():
    # CDiT-micro: count the Linear / conv MACs with a forward hook and compare (attention products
    # and the context patch embedding excluded on both sides).
    m = randomize(CDiT(MICRO))
    d = cdit_inputs(B=1)
    macs = []

    def hook(mod, inp, out):
        if isinstance(mod, nn.Linear):
            macs.append(inp[0].numel() // inp[0].shape[-1] * mod.in_features * mod.out_features)

    hs = [mod.register_forward_hook(hook) for mod in m.modules() if isinstance(mod, nn.Linear)]
    ctx = m.embed_context(d["x_cond"])
    with torch.no_grad():
        _call_cdit(m, d, context_tokens=ctx)
    for h in hs:
        h.remove()
    L, D, N = MICRO.num_patches, MICRO.hidden_size, MICRO.context_size
    attn = MICRO.depth * 2 * (2 * L * L * D + 2 * L * (N * L + 1) * D)
    cross_kv = MICRO.depth * 2 * (2 * N * L * D * D)  # K/V are F.linear calls, not Linear modules
    cross_q = MICRO.depth * 2 * L * D * D
    patch = 2 * L * 12 * D
    emb = 2 * sum(mm.in_features * mm.out_features for name in ("t_embedder", "time_embedder", "y_embedder")
                  for mm in getattr(m, name).modules() if isinstance(mm, nn.Linear))
    counted = 2 * sum(macs) - emb
    assert step_flops(MICRO, 1) == pytest.approx(counted + attn + cross_kv + cross_q + patch, rel=1e-9)


def test_compile_falls_back_to_eager(cdit, monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("no compiler here")

    fm = FastModel(cdit, dtype=torch.float32, fast_kernels=False)
    fm._core, fm.compiled = broken, True  # as if torch.compile produced a failing graph
    d = cdit_inputs()
    with pytest.warns(UserWarning, match="falling back"):
        out = _call_cdit(fm, d)
    assert not fm.compiled
    with torch.no_grad():
        assert torch.equal(out, _call_cdit(cdit, d))
    monkeypatch.setattr(torch, "compile", broken)
    with pytest.warns(UserWarning, match="unavailable"):
        fm2 = FastModel(cdit, dtype=torch.float32, compile=True)
    assert not fm2.compiled


def test_cache_hit_for_fresh_views_of_the_same_tensors(acdit):
    fm = FastModel(acdit, dtype=torch.float32, fast_kernels=False)
    d = acdit_inputs(K=1, masks=False)
    y, rel = d["actions"][:, 0], d["rel_t"][:, 0]
    x = d["x"]
    fm(x, d["t"], y[:, None], rel[:, None], d["context"])  # as rollout/model.py calls it each step
    first = fm._cache
    out = fm(x, d["t"], y[:, None], rel[:, None], d["context"])
    assert fm._cache is first
    with torch.no_grad():
        ref = acdit(x, d["t"], y[:, None], rel[:, None], d["context"])
    assert torch.equal(out, ref)


def test_model_world_model_fast_hook(tmp_path):
    """ModelWorldModel(fast=True) rolls out the same frames as the fp32 path, to bf16 tolerance."""
    from drnwm import models
    from drnwm.rollout.model import ModelWorldModel
    from drnwm.rollout.rollout import rollout

    cfg = models.cdit_config("CDiT-micro", input_size=16, in_channels=3)
    model = randomize(models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=3)), std=0.02)
    models.save_pretrained(model, tmp_path / "m", extra_config={
        "tokenizer": {"name": "pixel", "space_to_depth": 1}, "image_size": 16, "metric_waypoint_spacing": 0.25})
    wm = ModelWorldModel.from_pretrained(tmp_path / "m", sampler="ddim", steps=2)
    fast = ModelWorldModel(wm.model, wm.tokenizer, wm.sampler, spacing=wm.spacing, image_size=wm.image_size,
                           camera=wm.camera, fast=True)
    assert isinstance(fast.model, FastModel) and fast.is_acdit and fast.supports_future
    case = arc_case(16)
    a = rollout(wm, case, "anchor", 8, seed=3).frames
    b = rollout(fast, case, "anchor", 8, seed=3).frames
    assert (a - b).abs().mean() < 0.05  # bf16 (random weights saturate pixels: a mean, not a max)
    fast.model = FastModel(wm.model, dtype=torch.float32)  # the same wiring in fp32 is exact
    torch.testing.assert_close(rollout(fast, case, "anchor", 8, seed=3).frames, a, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("native", [False, True])
def test_fast_path_warns_on_a_cpu_without_bf16_instructions(cdit, monkeypatch, native):
    """Without AVX512-BF16 / AMX, bf16 is emulated and the fast path is slower than fp32 (measured
    5-6x on an AVX2 EPYC): FastModel warns; with them, or in fp32, it does not."""
    import warnings

    import drnwm.fastpath.fast as fast

    monkeypatch.setattr(fast, "cpu_has_native_bf16", lambda: native)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fm = FastModel(cdit)
        FastModel(cdit, dtype=torch.float32)
    slow = [w for w in caught if "no bf16 matrix instructions" in str(w.message)]
    assert fm.slow_bf16 is (not native) and len(slow) == (0 if native else 1)
