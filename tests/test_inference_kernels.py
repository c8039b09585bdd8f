"""The fast path's kernels compute the model's math: attention equal to SDPA over the concatenated
keys (bias key folded in by log-sum-exp), chunk attention frame-major without SDPA, the exp-form
tanh-GELU; FastModel with them agrees with the model in fp32, and compiled in bf16."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from drnwm.fastpath import FastModel, additive_mask
from drnwm.fastpath.kernels import (FastChunkAttention, FastCrossAttention, attention_with_bias_key,
                                   chunk_attention, gelu_tanh_exp, split_bias_mask)
from drnwm.models.attention_masks import cross_attention_mask
from drnwm.models import ACDiT, CDiT
from drnwm.models.cdit import CrossAttention, Mlp

from test_inference import MICRO, _call_acdit, _call_cdit, acdit_inputs, cdit_inputs, randomize, rel_err


def _qkv(B=2, H=3, Lq=7, Lk=10, d=8, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)  # noqa: E731
    return r(B, H, Lq, d), r(B, H, Lk, d), r(B, H, Lk, d), r(H, d) * 3, r(H, d)


def _reference(q, k, v, kb, vb, bool_mask=None):
    B = q.shape[0]
    k2 = torch.cat([k, kb.expand(B, -1, -1).unsqueeze(2)], 2)
    v2 = torch.cat([v, vb.expand(B, -1, -1).unsqueeze(2)], 2)
    m = None if bool_mask is None else F.pad(bool_mask, (0, 1), value=True)
    return F.scaled_dot_product_attention(q, k2, v2, attn_mask=m)


def test_bias_key_fold_equals_concatenated_keys():
    q, k, v, kb, vb = _qkv()
    torch.testing.assert_close(attention_with_bias_key(q, k, v, kb, vb), _reference(q, k, v, kb, vb),
                               atol=1e-6, rtol=1e-5)


def test_bias_key_fold_with_mask_and_a_dominant_bias_key():
    q, k, v, kb, vb = _qkv(seed=1)
    kb = kb * 20  # the bias key dominates some rows: the max-subtracted merge must stay finite
    g = torch.Generator().manual_seed(5)
    keep = torch.rand(2, 1, 7, 10, generator=g) > 0.6
    keep[..., 0] = True  # every row keeps a key
    add = torch.where(keep, 0.0, float("-inf"))
    out = attention_with_bias_key(q, k, v, kb, vb, add)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, _reference(q, k, v, kb, vb, keep), atol=1e-5, rtol=1e-4)


def test_bias_key_fold_bf16_close():
    q, k, v, kb, vb = _qkv(Lk=785 // 5, dtype=torch.bfloat16)
    out = attention_with_bias_key(q, k, v, kb, vb).float()
    ref = _reference(*(z.float() for z in (q, k, v, kb, vb)))
    assert (out - ref).abs().max() < 2e-2


def test_chunk_attention_equals_sdpa_over_frames():
    g = torch.Generator().manual_seed(3)
    B, K, L, H, d = 2, 3, 5, 2, 4
    q, k, v = (torch.randn(B, K, L, H, d, generator=g) for _ in range(3))
    to_seq = lambda z: z.permute(0, 2, 3, 1, 4).reshape(B * L, H, K, d)  # noqa: E731  one sequence per token
    ref = F.scaled_dot_product_attention(to_seq(q), to_seq(k), to_seq(v))
    ref = ref.reshape(B, L, H, K, d).permute(0, 3, 1, 2, 4)
    torch.testing.assert_close(chunk_attention(q, k, v), ref, atol=1e-6, rtol=1e-5)


def test_split_bias_mask_only_when_safe():
    M = torch.rand(2, 16, 16, generator=torch.Generator().manual_seed(0)) > 0.5
    full = additive_mask(cross_attention_mask(M, n_context=4, geometry_frame=-1, n_extra_keys=1), torch.float32)
    split = split_bias_mask(full)
    assert isinstance(split, dict) and split["keys"].shape[-1] == 4 * 16
    closed_bias = full.clone()
    closed_bias[..., -1] = float("-inf")  # a user mask that closes the bias key: generic path
    assert split_bias_mask(closed_bias) is closed_bias
    only_bias = full.clone()
    only_bias[0, 0, 0, :-1] = float("-inf")  # a row whose only open key is the bias key
    assert split_bias_mask(only_bias) is only_bias
    assert split_bias_mask(None) is None


def test_fast_attention_installed_and_model_agrees_in_fp32():
    cdit, ac = randomize(CDiT(MICRO)), randomize(ACDiT(MICRO))
    fm = FastModel(cdit, dtype=torch.float32, compiled_kernels=True)  # the fold is on by default only when compiled
    assert isinstance(fm.model.blocks[0].cttn, FastCrossAttention) and fm.model.blocks[0].cttn.fold_bias_key
    d = cdit_inputs()
    with torch.no_grad():
        torch.testing.assert_close(_call_cdit(fm, d), _call_cdit(cdit, d), atol=1e-5, rtol=1e-4)
    fa = FastModel(ac, dtype=torch.float32, compiled_kernels=True)
    assert isinstance(fa.model.blocks[0].fttn, FastCrossAttention)
    assert isinstance(fa.model.blocks[0].chunk_attn, FastChunkAttention)
    assert type(ac.blocks[0].cttn) is CrossAttention  # the original model is untouched
    da = acdit_inputs()  # masks on past and future, every gate open
    with torch.no_grad():
        torch.testing.assert_close(_call_acdit(fa, da), _call_acdit(ac, da), atol=1e-5, rtol=1e-4)


def test_exp_form_gelu_equals_tanh_gelu():
    x = torch.cat([torch.linspace(-12, 12, 2001), torch.tensor([-80.0, -30.0, 30.0, 80.0])])
    torch.testing.assert_close(gelu_tanh_exp(x), F.gelu(x, approximate="tanh"), atol=1e-6, rtol=1e-5)
    assert torch.isfinite(gelu_tanh_exp(x)).all()
    xb = x.bfloat16()
    assert (gelu_tanh_exp(xb).float() - F.gelu(xb.float(), approximate="tanh")).abs().max() < 0.1  # bf16 rounding


def test_compiled_kernels_only_when_asked():
    cdit = randomize(CDiT(MICRO))
    eager = FastModel(cdit)
    assert not eager.model.blocks[0].cttn.fold_bias_key and not eager.model.blocks[0].mlp.exp_gelu
    forced = FastModel(cdit, compiled_kernels=True)
    assert forced.model.blocks[0].cttn.fold_bias_key and forced.model.blocks[0].mlp.exp_gelu
    plain = FastModel(cdit, fast_kernels=False)
    assert type(plain.model.blocks[0].mlp) is Mlp


def test_compiled_fast_path_agrees_with_fp32():
    """Real torch.compile (inductor, frozen weights) on the micro models: bf16 agrees with fp32 as
    the eager fast path does, AC-DiT with masks and open gates included."""
    cdit, ac = randomize(CDiT(MICRO)), randomize(ACDiT(MICRO))
    fm = FastModel(cdit, compile=True)
    d = cdit_inputs()
    out = _call_cdit(fm, d)
    if not fm.compiled:
        pytest.skip("torch.compile is not usable on this machine (fell back to eager)")
    with torch.no_grad():
        ref = _call_cdit(cdit, d)
    assert rel_err(out, ref) < 2e-2
    fa = FastModel(ac, compile=True)
    da = acdit_inputs()
    out_a = _call_acdit(fa, da)
    with torch.no_grad():
        ref_a = _call_acdit(ac, da)
    assert fa.compiled and rel_err(out_a, ref_a) < 2e-2


def test_bias_key_fold_without_the_cpu_kernel(monkeypatch):
    """Devices without the CPU flash op (CUDA) take the concatenation path: same result."""
    import drnwm.fastpath.kernels as kernels

    monkeypatch.setattr(kernels, "_cpu_flash", None)
    q, k, v, kb, vb = _qkv(seed=2)
    keep = torch.rand(2, 1, 7, 10, generator=torch.Generator().manual_seed(1)) > 0.5
    keep[..., 0] = True
    add = torch.where(keep, 0.0, float("-inf"))
    torch.testing.assert_close(kernels.attention_with_bias_key(q, k, v, kb, vb, add),
                               _reference(q, k, v, kb, vb, keep), atol=1e-5, rtol=1e-4)


def test_wrong_mask_width_is_a_clear_error():
    cdit = randomize(CDiT(MICRO))
    fm = FastModel(cdit, dtype=torch.float32, compiled_kernels=True)
    d = cdit_inputs()
    wrong = torch.ones(3, 16, 4 * 16, dtype=torch.bool)  # forgot the bias key column
    with pytest.raises(ValueError, match="keys"):
        _call_cdit(fm, d, cross_mask=wrong)
