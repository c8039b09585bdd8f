"""Kernels of the fast inference path: the same math as the model's attention and MLP, less work on
CPU. They replace the modules of the cast inference copy only (`install_fast_kernels`); the model
files keep the plain code.

Why these exist (measured on the 2-core AMX CPU, bf16, 2 threads, docs/inference.md):
- NWM's cross-attention appends one learnt bias key/value (nn.MultiheadAttention's add_bias_kv) to
  the N*L context keys: 785 keys for 4 frames of 196 tokens. The CPU flash kernel is markedly
  slower on that odd key count than on 784 (measured 7.4 vs 5.6 ms at batch 8; bf16 VNNI packs
  keys in pairs, a likely reason), and the concatenation itself copies the K/V every step. `attention_with_bias_key` runs flash attention
  over the N*L keys, gets its log-sum-exp, and folds the single bias key in exactly:
      out = (o * e^lse + e^s_b * v_b) / (e^lse + e^s_b),   s_b = q . k_b / sqrt(d)
  (computed with the max subtracted, in fp32). On other devices it is the concatenation + SDPA.
  The merge is a few elementwise passes over (B, H, Lq, d): under torch.compile they fuse into one
  and the fold wins; in eager they cost more than they save, so FastModel folds only when compiled.
- AC-DiT's chunk attention (TA) attends over the K <= 4 frames of a chunk at each token: the model
  transposes (B*K, L, D) -> (B*L, K, D) and back around an SDPA over B*L sequences of K keys, whose
  per-sequence cost dominates. `FastChunkAttention` computes the same thing in the frame-major
  layout (scores as a broadcast product summed over the head dim, fp32 softmax over K): no
  transposes, no tiny matmuls, and torch.compile fuses it.
- The MLP's tanh-GELU: 0.5 x (1 + tanh(u)) == x * sigmoid(2u) == x / (1 + exp(-2u)) with
  u = sqrt(2/pi) (x + 0.044715 x^3). Compiled, the exp form runs ~2x faster than inductor's tanh
  or oneDNN's gelu_tanh post-op (fc1 + GELU of 1568x1536: 2.7 ms vs 4.5-4.9 ms) and gives the same
  bf16 values (max difference 0 on that test). Used only when compiled (`FastMlp.exp_gelu`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from drnwm.models.acdit import ChunkAttention
from drnwm.models.cdit import CrossAttention, Mlp, merge_heads, plain_layer_norm, split_heads

_cpu_flash = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)


def attention_with_bias_key(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, k_bias: torch.Tensor,
                            v_bias: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Softmax attention over [k; k_bias] with the bias key always attendable.

    Args:
        q: (B, H, Lq, d); k, v: (B, H, Lk, d); k_bias, v_bias: (H, d) or (B, H, d) one extra key/value.
        mask: None, or an additive float mask (B | 1, 1 | H, Lq, Lk) over the Lk keys only (the bias
            key is open); every row must keep at least one finite entry (the caller checks this).
    Returns:
        (B, H, Lq, d), equal (up to rounding) to SDPA over the Lk + 1 keys.
    """
    d = q.shape[-1]
    if k_bias.dim() == 2:
        k_bias, v_bias = k_bias.unsqueeze(0), v_bias.unsqueeze(0)
    if q.device.type != "cpu" or _cpu_flash is None:
        B = q.shape[0]
        kb = k_bias.unsqueeze(2).expand(B, -1, 1, d).to(k.dtype)
        vb = v_bias.unsqueeze(2).expand(B, -1, 1, d).to(v.dtype)
        if mask is not None:
            mask = F.pad(mask, (0, 1))  # the bias key: additive 0 = open
        return F.scaled_dot_product_attention(q, torch.cat([k, kb], 2), torch.cat([v, vb], 2), attn_mask=mask)
    out, lse = _cpu_flash(q, k, v, attn_mask=mask)
    s_b = torch.einsum("bhqd,bhd->bhq", q.float(), k_bias.float()) / math.sqrt(d)  # (B, H, Lq)
    m = torch.maximum(lse, s_b)
    w_keys, w_bias = torch.exp(lse - m), torch.exp(s_b - m)
    num = out.float() * w_keys.unsqueeze(-1) + w_bias.unsqueeze(-1) * v_bias.float().unsqueeze(2)
    return (num / (w_keys + w_bias).unsqueeze(-1)).to(q.dtype)


def chunk_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Attention across the frame axis. q, k, v (B, K, L, H, d) -> (B, K, L, H, d):
    out[b, i, l, h] = sum_j softmax_j(q[b, i, l, h] . k[b, j, l, h] / sqrt(d)) v[b, j, l, h]."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    scores = (q.unsqueeze(2).float() * k.unsqueeze(1).float()).sum(-1) * scale   # (B, Ki, Kj, L, H)
    probs = torch.softmax(scores, dim=2)
    return (probs.unsqueeze(-1) * v.unsqueeze(1).float()).sum(2).to(q.dtype)


class FastCrossAttention(CrossAttention):
    """CrossAttention whose bias key is folded in by `attention_with_bias_key` (no K/V concat)
    when `fold_bias_key` is set (else the model's code runs).

    Accepts the masks FastModel prepares: None, or a dict {"keys": additive mask over the N*L keys}
    (the bias column was checked open), or a plain mask (then the generic path runs)."""

    fold_bias_key = True

    def forward(self, query, kv, attn_mask=None):
        if (not self.fold_bias_key or self.bias_k is None
                or (attn_mask is not None and not isinstance(attn_mask, dict))):
            return super().forward(query, kv, attn_mask)
        D, H = query.shape[-1], self.num_heads
        w_q, b_q = self.in_proj_weight[:D], self.in_proj_bias[:D]
        q = split_heads(F.linear(query, w_q, b_q), H)
        k, v = F.linear(kv, self.in_proj_weight[D:], self.in_proj_bias[D:]).chunk(2, dim=-1)  # one matmul
        k, v = split_heads(k, H), split_heads(v, H)
        k_bias = self.bias_k.view(H, D // H)
        v_bias = self.bias_v.view(H, D // H)
        mask = None if attn_mask is None else attn_mask["keys"]
        if mask is not None and mask.shape[-1] != k.shape[2]:
            raise ValueError(f"cross-attention mask has {mask.shape[-1]} context keys (+ the bias key), "
                             f"expected {k.shape[2]}")
        return self.out_proj(merge_heads(attention_with_bias_key(q, k, v, k_bias, v_bias, mask)))


class FastChunkAttention(ChunkAttention):
    """ChunkAttention (TA) computed frame-major by `chunk_attention`; same parameters and result."""

    def forward(self, x: torch.Tensor, K: int) -> torch.Tensor:
        """x (B*K, L, D) -> (B*K, L, D)."""
        BK, L, D = x.shape
        H = self.attn.num_heads
        seq = plain_layer_norm(x.view(BK // K, K, L, D)) + self.frame_embed[:K, None]
        q, k, v = self.attn.qkv(seq).view(BK // K, K, L, 3, H, D // H).unbind(3)
        return self.attn.proj(chunk_attention(q, k, v).reshape(BK, L, D))


def gelu_tanh_exp(x: torch.Tensor) -> torch.Tensor:
    """tanh-approximated GELU written as x / (1 + exp(-2u)), u = sqrt(2/pi) (x + 0.044715 x^3);
    computed in fp32, returned in x's dtype. Limits: -> 0 for x -> -inf (exp -> inf), x for x -> inf."""
    xf = x.float()
    return (xf / (1 + torch.exp(-1.5957691216057308 * (xf + 0.044715 * xf * xf * xf)))).to(x.dtype)


class FastMlp(Mlp):
    """Mlp with `gelu_tanh_exp` when `exp_gelu` is set (else the model's nn.GELU)."""

    exp_gelu = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.exp_gelu:
            return super().forward(x)
        return self.fc2(gelu_tanh_exp(self.fc1(x)))


def split_bias_mask(mask: torch.Tensor | None):
    """A prepared additive mask (B, 1, Lq, Lk + 1) -> {"keys": (B, 1, Lq, Lk) contiguous} when its
    last (bias) column is open everywhere and every row keeps a finite key among the first Lk;
    otherwise the mask itself (FastCrossAttention then takes the generic path). None -> None."""
    if mask is None:
        return None
    keys, bias = mask[..., :-1], mask[..., -1]
    if bool((bias == 0).all()) and bool(torch.isfinite(keys).any(dim=-1).all()):
        return {"keys": keys.contiguous()}
    return mask


def install_fast_kernels(model: torch.nn.Module, compiled: bool = True) -> torch.nn.Module:
    """Swap, in place, every CrossAttention for FastCrossAttention, every ChunkAttention for
    FastChunkAttention and every Mlp for FastMlp (same parameters, same math). The bias-key fold
    and the exp-form GELU are switched on only for `compiled` models, where their elementwise work
    fuses; TA's frame-major form is used in both. Use on the cast inference copy only."""
    for module in model.modules():
        if type(module) is CrossAttention:
            module.__class__ = FastCrossAttention
            module.fold_bias_key = compiled
        elif type(module) is Mlp:
            module.__class__ = FastMlp
            module.exp_gelu = compiled
        elif type(module) is ChunkAttention:
            module.__class__ = FastChunkAttention
    return model
