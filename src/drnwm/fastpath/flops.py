"""Analytic FLOPs of one denoising step, from the config (2 FLOPs per multiply-add).

Counted: every Linear / patch-conv matmul (target patch embedding, adaLN, qkv/proj, the
cross-attention projections of the N*L context tokens (+ bias key), FA's projections of the anchor,
TA's qkv/proj, MLP, final layer), and the attention score (QK^T) and value (PV) products.
Not counted: norms, softmax, activations, elementwise modulation, the sinusoidal embedders, and the
step-invariant context / anchor patch embedding (the fast path does it once per sample).
"""

from __future__ import annotations

from drnwm.models.cdit import CDiTConfig


def step_flops(cfg: CDiTConfig, batch: int, K: int = 1, future: bool = False, chunk_attn: bool = False) -> float:
    """FLOPs of one step over batch * K target frames (CDiT: K = 1, future/chunk_attn False)."""
    h, L, N, f = cfg.hidden_size, cfg.num_patches, cfg.context_size, int(cfg.hidden_size * cfg.mlp_ratio)
    p2c = cfg.patch_size ** 2 * cfg.in_channels
    mm = lambda m, k, n: 2.0 * m * k * n  # noqa: E731
    blk = mm(1, h, 11 * h)                                          # adaLN
    blk += mm(L, h, 3 * h) + mm(L, h, h) + 2 * mm(L, h, L)          # SA: qkv, proj, QK^T + PV
    blk += mm(L, h, h) + mm(N * L, h, 2 * h) + 2 * mm(L, h, N * L + 1) + mm(L, h, h)  # PA
    blk += mm(L, h, f) + mm(L, f, h)                                # MLP
    if future:
        blk += mm(1, h, 4 * h) + mm(L, h, h) + mm(L, h, 2 * h) + 2 * mm(L, h, L + 1) + mm(L, h, h)  # FA
    if chunk_attn and K > 1:
        blk += mm(L, h, 3 * h) + mm(L, h, h) + 2 * mm(L, h, K)      # TA (per frame: K keys per token)
    per_frame = mm(L, p2c, h) + cfg.depth * blk + mm(1, h, 2 * h) + mm(L, h, p2c * cfg.out_channels // cfg.in_channels)
    return batch * K * per_frame
