"""Model benchmarks (CPU, fp32): one denoising step of CDiT-S/2 (224 px, 4 context frames) and of
CDiT-tiny at batch 1 and 8; AC-DiT step vs CDiT step at equal target tokens; achieved GFLOP/s vs
the machine's measured 2048^3 matmul (fp32, bf16); analytic AC-DiT-XL fine-tuning memory.

FLOPs are counted analytically from the config (2 per multiply-add, matmuls only: patch embedding,
qkv/proj, cross-attention projections of the N*L context tokens, attention scores and values, MLP,
adaLN and final layers); norms, softmax and activations are ignored.
"""

from __future__ import annotations

import time

import torch

from drnwm.models import ACDiT, CDiT, cdit_config
from drnwm.models.cdit import CDiTConfig, cdit_param_count


def _time(fn, repeats):
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def cdit_step_flops(cfg: CDiTConfig, batch: int, K: int = 1, future: bool = False, chunk: bool = False) -> float:
    h, L, N, f = cfg.hidden_size, cfg.num_patches, cfg.context_size, int(cfg.hidden_size * cfg.mlp_ratio)
    p2c = cfg.patch_size ** 2 * cfg.in_channels
    frames = batch * K
    per_frame = 2 * L * p2c * h                                  # target patch embedding
    block = 2 * L * h * 3 * h + 2 * L * h * h + 4 * L * L * h      # self-attention
    block += 2 * L * h * h + 2 * (N * L) * h * 2 * h + 4 * L * (N * L + 1) * h + 2 * L * h * h  # cross
    block += 2 * 2 * L * h * f + 2 * h * 11 * h                   # mlp, adaLN
    if future:
        block += 2 * L * h * h + 2 * L * h * 2 * h + 4 * L * (L + 1) * h + 2 * L * h * h + 2 * h * 4 * h
    if chunk and K > 1:
        block += 2 * L * h * 3 * h + 2 * L * h * h + 4 * L * K * h
    per_frame += cfg.depth * block + 2 * L * h * p2c * 2 + 2 * h * 2 * h
    ctx = 2 * N * L * p2c * h * batch                             # context embedding (once per sample)
    return frames * per_frame + ctx


def matmul_gflops(dtype, n=2048, repeats=3):
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n ** 3 / _time(lambda: a @ b, repeats) / 1e9


def finetune_memory_gb(cfg: CDiTConfig, batch=4, K=3, checkpointing=False):
    """fp32 weights + grads + AdamW (2 moments) = 16 B/param; bf16 activations ~ saved tensors per
    block per token (analytic, see docs/models.md)."""
    with torch.device("meta"):  # AC-DiT's exact parameter count without allocating it
        params = sum(p.numel() for p in ACDiT(cfg).parameters())
    state = params * 16
    h, L, N, f = cfg.hidden_size, cfg.num_patches, cfg.context_size, int(cfg.hidden_size * cfg.mlp_ratio)
    tokens = batch * K * L
    # per block saved activations (elements): inputs of every Linear + attention outputs + MLP hidden
    per_block = tokens * (14 * h + 2 * f) + batch * K * (N * L) * 3 * h + tokens * 2 * h
    act = 2 * (per_block * cfg.depth if not checkpointing else per_block + tokens * h * cfg.depth)
    return state / 1e9, act / 1e9


def run(quick: bool = False) -> list[dict]:
    torch.manual_seed(0)
    repeats = 2 if quick else 5
    rows = []
    peak32, peak16 = matmul_gflops(torch.float32), matmul_gflops(torch.bfloat16, repeats=2)
    rows += [dict(metric="matmul 2048^3 fp32", value=peak32, unit="GFLOP/s"),
             dict(metric="matmul 2048^3 bf16", value=peak16, unit="GFLOP/s")]
    for name, batches in [("CDiT-tiny", [1, 8]), ("CDiT-S/2", [1] if quick else [1, 8])]:
        cfg = cdit_config(name)
        model = CDiT(cfg).eval()
        S, C = cfg.input_size, cfg.in_channels
        for B in batches:
            x, xc = torch.randn(B, C, S, S), torch.randn(B, cfg.context_size, C, S, S)
            t, y, r = torch.randint(0, 1000, (B,)), torch.randn(B, 3), torch.rand(B)
            with torch.no_grad():
                sec = _time(lambda: model(x, t, y, xc, r), repeats)
            gf = cdit_step_flops(cfg, B) / sec / 1e9
            rows.append(dict(metric=f"{name} step", config=f"batch {B}", value=sec * 1e3, unit="ms",
                             gflops=round(gf, 1), pct_of_fp32_matmul=round(100 * gf / peak32, 1)))
    # AC-DiT vs CDiT at equal target tokens: B chunks of K frames vs B*K one-shot targets
    for name in ["CDiT-tiny"] + ([] if quick else ["CDiT-S/2"]):
        cfg = cdit_config(name)
        cdit = CDiT(cfg).eval()
        ac = ACDiT.from_cdit(cdit).eval()
        B, K, S, C = 2, 3, cfg.input_size, cfg.in_channels
        ctx = torch.randn(B, cfg.context_size, C, S, S)
        x = torch.randn(B, K, C, S, S)
        t = torch.randint(0, 1000, (B,))
        with torch.no_grad():
            sec_c = _time(lambda: cdit(x.flatten(0, 1), t.repeat_interleave(K), torch.randn(B * K, 3),
                                       ctx.repeat_interleave(K, 0), torch.rand(B * K)), repeats)
            sec_a = _time(lambda: ac(x, t, torch.randn(B, K, 3), torch.rand(B, K), ctx, torch.randn(B, C, S, S),
                                     torch.randn(B, K, 3), torch.rand(B, K)), repeats)
        rows.append(dict(metric=f"AC-DiT/CDiT step time ({name})", config=f"{B} chunks x K={K} vs batch {B * K}",
                         value=sec_a / sec_c, unit="x", target="<= 1.3"))
        n_ac = sum(p.numel() for p in ac.parameters())
        rows.append(dict(metric=f"AC-DiT params / CDiT params ({name})", value=n_ac / cdit_param_count(cfg), unit="x"))
    xl = cdit_config("CDiT-XL/2")
    for ckpt in (False, True):
        st, act = finetune_memory_gb(xl, checkpointing=ckpt)
        rows.append(dict(metric="AC-DiT-XL fine-tune memory (analytic)",
                         config=f"batch 4 chunks K=3, grad ckpt {'on' if ckpt else 'off'}",
                         value=st + act, unit="GB", weights_grads_adam_gb=round(st, 1), activations_bf16_gb=round(act, 1)))
    return rows
