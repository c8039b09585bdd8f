"""CDiT (NWM semantics, param counts, SDPA attention, masks) and AC-DiT (invariants, gates)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from drnwm.models.attention_masks import cross_attention_mask
from drnwm.models import ACDiT, ACDiTConfig, CDIT_CONFIGS, CDiT, cdit_config, cdit_param_count, count_parameters
from drnwm.models.cdit import CrossAttention

MICRO = cdit_config("CDiT-micro")  # 3x8x8 input, patch 2 -> 16 tokens, hidden 64, 2 heads


def randomize(model: nn.Module, std: float = 0.05) -> nn.Module:
    """NWM's init zeroes adaLN and the output layer (output would be 0): use random weights."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model


def inputs(B=2, N=4, C=3, S=8):
    g = torch.Generator().manual_seed(2)
    return dict(x=torch.randn(B, C, S, S, generator=g), t=torch.randint(0, 1000, (B,), generator=g),
                y=torch.randn(B, 3, generator=g), x_cond=torch.randn(B, N, C, S, S, generator=g),
                rel_t=torch.rand(B, generator=g))


# ---------------------------------------------------------------------------------------------
# A direct transcription of NWM's forward semantics with torch's own modules (nn.MultiheadAttention
# with add_bias_kv, explicit softmax self-attention), reading the same state dict.
# ---------------------------------------------------------------------------------------------
def nwm_reference_forward(sd: dict, cfg, x, t, y, x_cond, rel_t):
    h, heads, p, N = cfg.hidden_size, cfg.num_heads, cfg.patch_size, cfg.context_size

    def lin(z, name):
        return F.linear(z, sd[name + ".weight"], sd[name + ".bias"])

    def temb(z, name):  # z (B, 1), "cos then sin"
        half = 128
        freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32) / half)
        args = z.float() * freqs[None]
        e = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        return lin(F.silu(lin(e, name + ".mlp.0")), name + ".mlp.2")

    def patch(z):
        return F.conv2d(z, sd["x_embedder.proj.weight"], sd["x_embedder.proj.bias"], stride=p).flatten(2).transpose(1, 2)

    ln = lambda z: F.layer_norm(z, (h,), eps=1e-6)  # noqa: E731
    mod = lambda z, sh, sc: z * (1 + sc.unsqueeze(1)) + sh.unsqueeze(1)  # noqa: E731
    xt = patch(x) + sd["pos_embed"][N:]
    xc = patch(x_cond.flatten(0, 1)).unflatten(0, (x.shape[0], N)) + sd["pos_embed"][:N]
    xc = xc.flatten(1, 2)
    c = temb(t[..., None], "t_embedder") + temb(rel_t[..., None], "time_embedder")
    c = c + torch.cat([temb(y[..., 0:1], "y_embedder.x_emb"), temb(y[..., 1:2], "y_embedder.y_emb"),
                       temb(y[..., 2:3], "y_embedder.angle_emb")], dim=-1)
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        m = lin(F.silu(c), b + "adaLN_modulation.1").chunk(11, dim=1)
        z = mod(ln(xt), m[0], m[1])
        B, L, _ = z.shape
        qkv = lin(z, b + "attn.qkv").reshape(B, L, 3, heads, h // heads).permute(2, 0, 3, 1, 4)
        att = (qkv[0] @ qkv[1].transpose(-2, -1) / math.sqrt(h // heads)).softmax(-1) @ qkv[2]
        xt = xt + m[2].unsqueeze(1) * lin(att.transpose(1, 2).reshape(B, L, h), b + "attn.proj")
        mha = nn.MultiheadAttention(h, heads, add_bias_kv=True, bias=True, batch_first=True)
        mha.load_state_dict({k[len(b + "cttn."):]: v for k, v in sd.items() if k.startswith(b + "cttn.")})
        kv = mod(ln(xc), m[3], m[4])
        xt = xt + m[7].unsqueeze(1) * mha(mod(ln(xt), m[5], m[6]), kv, kv, need_weights=False)[0]
        mlp = lin(F.gelu(lin(mod(ln(xt), m[8], m[9]), b + "mlp.fc1"), approximate="tanh"), b + "mlp.fc2")
        xt = xt + m[10].unsqueeze(1) * mlp
    sh, sc = lin(F.silu(c), "final_layer.adaLN_modulation.1").chunk(2, dim=1)
    out = lin(mod(ln(xt), sh, sc), "final_layer.linear")
    g, co = cfg.grid_size, cfg.out_channels
    out = out.reshape(-1, g, g, p, p, co)
    return torch.einsum("nhwpqc->nchpwq", out).reshape(-1, co, g * p, g * p)


def test_cdit_matches_nwm_reference_semantics():
    model = randomize(CDiT(MICRO)).eval()
    inp = inputs()
    with torch.no_grad():
        ours = model(**inp)
        ref = nwm_reference_forward(model.state_dict(), MICRO, **inp)
    assert ours.shape == (2, 6, 8, 8)
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-4)


def test_nwm_state_dict_key_names():
    keys = set(CDiT(MICRO).state_dict())
    for k in ["x_embedder.proj.weight", "x_embedder.proj.bias", "pos_embed", "t_embedder.mlp.0.weight",
              "t_embedder.mlp.2.bias", "time_embedder.mlp.0.weight", "y_embedder.x_emb.mlp.0.weight",
              "y_embedder.y_emb.mlp.2.weight", "y_embedder.angle_emb.mlp.2.bias", "blocks.1.attn.qkv.weight",
              "blocks.1.attn.proj.bias", "blocks.1.cttn.in_proj_weight", "blocks.1.cttn.in_proj_bias",
              "blocks.1.cttn.bias_k", "blocks.1.cttn.bias_v", "blocks.1.cttn.out_proj.weight",
              "blocks.1.adaLN_modulation.1.weight", "blocks.1.mlp.fc1.weight", "blocks.1.mlp.fc2.bias",
              "final_layer.linear.weight", "final_layer.adaLN_modulation.1.bias"]:
        assert k in keys, k
    sd = CDiT(MICRO).state_dict()
    assert sd["pos_embed"].shape == (5, 16, 64)
    assert sd["y_embedder.x_emb.mlp.2.weight"].shape == (21, 21)
    assert sd["y_embedder.angle_emb.mlp.2.weight"].shape == (22, 22)


def test_param_count_small_built_exactly():
    model = CDiT("CDiT-S/2")
    n = count_parameters(model)
    assert n == cdit_param_count(CDIT_CONFIGS["CDiT-S/2"])
    assert abs(n - 50e6) / 50e6 < 0.05  # nwm-reference.md: ~50M


@pytest.mark.parametrize("name,table", [("CDiT-B/2", 200e6), ("CDiT-L/2", 700e6), ("CDiT-XL/2", 1e9)])
def test_param_count_large_on_meta(name, table):
    with torch.device("meta"):
        model = CDiT(name)
    n = count_parameters(model)
    assert n == cdit_param_count(CDIT_CONFIGS[name])
    assert abs(n - table) / table < 0.05


def test_cross_attention_equals_multihead_attention():
    mha = nn.MultiheadAttention(32, 4, add_bias_kv=True, bias=True, batch_first=True)
    ours = CrossAttention(32, 4)
    ours.load_state_dict(mha.state_dict())
    q, kv = torch.randn(2, 5, 32), torch.randn(2, 7, 32)
    torch.testing.assert_close(ours(q, kv), mha(q, kv, kv, need_weights=False)[0], atol=1e-5, rtol=1e-4)


def test_masked_key_has_zero_weight_and_no_nan():
    att = CrossAttention(16, 2)
    q, kv = torch.randn(1, 3, 16), torch.randn(1, 4, 16)
    mask = torch.ones(1, 3, 5, dtype=torch.bool)
    mask[:, :, 2] = False  # key 2 masked for every query
    kv2 = kv.clone()
    kv2[:, 2] = 100 * torch.randn(16)
    a, b = att(q, kv, mask), att(q, kv2, mask)
    torch.testing.assert_close(a, b)  # zero weight: the masked key's content does not matter
    assert not torch.allclose(att(q, kv), att(q, kv2))  # and unmasked it does
    # fully masked rows (all keys False) never produce NaN
    att_nb = CrossAttention(16, 2, add_bias_kv=False)
    full = torch.zeros(1, 3, 4, dtype=torch.bool)
    assert torch.isfinite(att_nb(q, kv, full)).all()


def test_cross_attention_mask_layout():
    L, N = 4, 3
    M = torch.zeros(2, L, L, dtype=torch.bool)
    M[0, 1, 2] = True  # source token 1 may feed goal token 2
    M[1] = True
    out = cross_attention_mask(M, n_context=N)
    assert out.shape == (2, L, N * L + 1)
    assert out[:, :, : (N - 1) * L].all() and out[:, :, -1].all()  # other frames and bias key open
    geo = out[0, :, (N - 1) * L: N * L]
    assert geo[2].tolist() == [False, True, False, False]  # transpose of M
    assert geo[0].all()  # goal token with no allowed source: unmasked, never empty
    single = cross_attention_mask(torch.zeros(1, L, L, dtype=torch.bool), n_context=1, n_extra_keys=0)
    assert single.any(-1).all()


def test_context_tokens_reuse_and_mask_changes_output():
    model = randomize(CDiT(MICRO)).eval()
    inp = inputs()
    with torch.no_grad():
        full = model(**inp)
        ctx = model.embed_context(inp["x_cond"])
        again = model(**{**inp, "x_cond": None}, context_tokens=ctx)
        M = torch.rand(2, 16, 16) > 0.7
        masked = model(**inp, cross_mask=cross_attention_mask(M, n_context=4))
    torch.testing.assert_close(full, again)
    assert torch.isfinite(masked).all() and not torch.allclose(masked, full)


def test_grad_checkpointing_same_gradients():
    inp = inputs()
    grads = []
    for ckpt in (False, True):
        torch.manual_seed(0)
        model = randomize(CDiT(cdit_config("CDiT-micro", grad_checkpointing=ckpt))).train()
        model(**inp).square().mean().backward()
        grads.append(model.blocks[0].attn.qkv.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])


# ---------------------------------------------------------------------------------------------
# AC-DiT
# ---------------------------------------------------------------------------------------------
def chunk_inputs(B=2, K=3, C=3, S=8):
    g = torch.Generator().manual_seed(3)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(x=r(B, K, C, S, S), t=torch.randint(0, 1000, (B,), generator=g), actions=r(B, K, 3),
                rel_t=torch.rand(B, K, generator=g), context=r(B, 4, C, S, S), future=r(B, C, S, S),
                actions_inv=r(B, K, 3), rel_t_future=torch.rand(B, K, generator=g))


def per_frame_cdit(cdit, inp):
    return torch.stack([cdit(inp["x"][:, k], inp["t"], inp["actions"][:, k], inp["context"], inp["rel_t"][:, k])
                        for k in range(inp["x"].shape[1])], dim=1)


@pytest.fixture
def cdit_and_acdit():
    cdit = randomize(CDiT(MICRO)).eval()
    return cdit, ACDiT.from_cdit(cdit).eval()


def test_acdit_from_cdit_equals_cdit_at_init(cdit_and_acdit):
    cdit, ac = cdit_and_acdit
    inp = chunk_inputs()
    with torch.no_grad():
        ref = per_frame_cdit(cdit, inp)
        with_future = ac(**inp)  # future anchor given, gates at zero
        no_future = ac(**{**inp, "future": None, "actions_inv": None, "rel_t_future": None})
        one = ac(inp["x"][:, :1], inp["t"], inp["actions"][:, :1], inp["rel_t"][:, :1], inp["context"])
    assert with_future.shape == (2, 3, 6, 8, 8)
    torch.testing.assert_close(with_future, ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(no_future, ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(one, ref[:, :1], atol=1e-5, rtol=1e-4)
    for k, v in cdit.state_dict().items():  # every pretrained weight copied
        torch.testing.assert_close(ac.state_dict()[k], v)


def _scramble(module):
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn_like(p))


@pytest.mark.parametrize("branch", ["future", "chunk", "cond"])
def test_each_branch_acts_only_once_its_gate_is_nonzero(cdit_and_acdit, branch):
    cdit, ac = cdit_and_acdit
    inp = chunk_inputs()
    with torch.no_grad():
        base = ac(**inp)
        # the branch's own weights do not matter while its gate is zero
        for b in ac.blocks:
            _scramble({"future": b.fttn, "chunk": b.chunk_attn, "cond": b.fttn}[branch])
        if branch == "cond":
            _scramble(ac.inv_y_embedder)
        torch.testing.assert_close(ac(**inp), base, atol=1e-5, rtol=1e-4)
        for b in ac.blocks:
            if branch == "future":
                b.gate_fut.fill_(0.5)
            elif branch == "chunk":
                b.gate_chunk.fill_(0.5)
        if branch == "cond":
            ac.gamma_cond.fill_(1.0)
        opened = ac(**inp)
    assert not torch.allclose(opened, base, atol=1e-4)
    assert torch.isfinite(opened).all()


def test_acdit_switches_and_masks(cdit_and_acdit):
    cdit, ac = cdit_and_acdit
    inp = chunk_inputs()
    with torch.no_grad():
        for b in ac.blocks:
            b.gate_fut.fill_(0.5)
        M = torch.rand(2, 3, 16, 16) > 0.6
        free = ac(**inp)
        masked = ac(**inp, mask_past=M, mask_future=M)
        zeros = torch.zeros(2, 3, 16, 16, dtype=torch.bool)
        all_masked = ac(**inp, mask_past=zeros, mask_future=zeros)
        no_mask = ACDiT.from_cdit(cdit, use_mask=False).eval()
        no_mask.load_state_dict(ac.state_dict())
        no_fut = ACDiT.from_cdit(cdit, use_future=False).eval()
        no_fut.load_state_dict(ac.state_dict())
        ignored = no_mask(**inp, mask_past=M, mask_future=M)
        fut_off = no_fut(**inp)
    assert not torch.allclose(masked, free) and torch.isfinite(all_masked).all()
    torch.testing.assert_close(ignored, free)
    torch.testing.assert_close(fut_off, per_frame_cdit(cdit, inp), atol=1e-5, rtol=1e-4)


def test_acdit_chunk_attn_switch_and_config_roundtrip(cdit_and_acdit):
    cdit, _ = cdit_and_acdit
    ac = ACDiT.from_cdit(cdit, use_chunk_attn=False).eval()
    for b in ac.blocks:
        b.gate_chunk.data.fill_(1.0)
    inp = chunk_inputs()
    with torch.no_grad():
        torch.testing.assert_close(ac(**inp), per_frame_cdit(cdit, inp), atol=1e-5, rtol=1e-4)
    cfg = ac.ac_cfg
    assert ACDiTConfig.from_dict(cfg.to_dict()) == cfg
    assert "gamma_cond" in ac.new_parameters() and not any(n.startswith("blocks.0.attn.") for n in ac.new_parameters())


def test_fa_without_bias_key_and_with_an_open_gate(cdit_and_acdit):
    """The FA-only deviation (docs/experiments/recipes.md, synthetic-ae-acdit-fa): no bias key in FA, its gate
    opened at init, PA's projections copied into FA. The anchor then changes the output from the
    first step (the paper's zero gate hides it), an all-False M_fut leaves no query without keys,
    and the config round-trips."""
    cdit, _ = cdit_and_acdit
    ac = ACDiT.from_cdit(cdit, future_bias_key=False, gate_fut_init=0.1, init_new_from_pretrained=True).eval()
    fttn, cttn = ac.blocks[0].fttn, cdit.blocks[0].cttn
    assert fttn.bias_k is None and fttn.n_extra_keys == 0 and cttn.bias_k is not None
    torch.testing.assert_close(fttn.in_proj_weight, cttn.in_proj_weight)
    assert all(torch.all(b.gate_fut == 0.1) for b in ac.blocks)
    inp = chunk_inputs()
    with torch.no_grad():
        out = ac(**inp)
        other = ac(**{**inp, "future": torch.roll(inp["future"], 1, 0)})
        zeros = torch.zeros(2, 3, 16, 16, dtype=torch.bool)
        all_masked = ac(**inp, mask_past=zeros, mask_future=zeros)
    assert not torch.allclose(out, other, atol=1e-4)
    assert torch.isfinite(all_masked).all()
    assert ACDiTConfig.from_dict(ac.ac_cfg.to_dict()) == ac.ac_cfg
