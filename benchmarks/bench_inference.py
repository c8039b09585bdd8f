"""Fast inference benchmark (CPU): fp32 model vs the fast path (bf16 weights/activations, cached
step-invariant work, prepared masks; optionally torch.compile) on

- NWM-equivalent CDiT-S/2 denoising steps (224 px -> 4x28x28 latents, 4 context frames), batch 1, 8;
- an AC-DiT-S/2 chunk step (K = 3 targets, epipolar masks, every gate non-zero as in a trained
  model) vs a CDiT-S/2 step over the same number of target tokens (batch 3);
- a full 16 s anchor rollout (64 frames at 4 Hz: 16 anchors generated one after another, then the
  16 chunks of 3 frames between them, DDIM 25) with AC-DiT-tiny: fp32 = one chunk at a time,
  fast = the 16 chunks batched;
- the agreement of fast-path and fp32 samples from the same noise on synthetic-world frames
  (pixel tokenizer, so decoding is the identity; PSNR on [-1, 1]).

GFLOP/s use `drnwm.inference.step_flops` (analytic, from the config; 2 FLOPs per MAC of every
matmul/conv plus attention QK^T and PV), the peak is a 2048^3 matmul measured in the same run.
Each configuration is timed `repeats` times after a warm-up; the median is reported. Weights are
random (no trained checkpoint is needed for timing); the machine may be shared, so numbers vary.
Set DRNWM_BENCH_COMPILE=1 to add torch.compile rows (inductor; compiling S/2 takes minutes here),
DRNWM_BENCH_THREADS=N for the torch thread count (default 1: on a shared 2-core machine two OpenMP
threads wait on each other and every small op slows down many times over).
"""

from __future__ import annotations

import math
import os
import statistics
import time

import torch

from drnwm.diffusion import make_sampler
from drnwm.inference import FastModel, FastSampler, step_flops
from drnwm.models import ACDiT, CDiT, cdit_config


def _median_time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def matmul_gflops(dtype, n=2048, repeats=5) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n ** 3 / _median_time(lambda: a @ b, repeats) / 1e9


def _randomize(model, std=0.02, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
        if hasattr(model, "gamma_cond"):  # a "trained" AC-DiT: every new branch open
            model.gamma_cond.fill_(0.5)
            for b in model.blocks:
                b.gate_fut.fill_(0.1)
                b.gate_chunk.fill_(0.1)
    return model.eval()


def _cdit_inputs(cfg, B, g):
    S, C = cfg.input_size, cfg.in_channels
    return (torch.randn(B, C, S, S, generator=g), torch.full((B,), 500), torch.randn(B, 3, generator=g),
            torch.randn(B, cfg.context_size, C, S, S, generator=g), torch.rand(B, generator=g))


def _acdit_inputs(cfg, B, K, g):
    S, C, L = cfg.input_size, cfg.in_channels, cfg.num_patches
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(x=r(B, K, C, S, S), t=torch.full((B,), 500), actions=r(B, K, 3), rel_t=torch.rand(B, K, generator=g),
                context=r(B, cfg.context_size, C, S, S), future=r(B, C, S, S), actions_inv=r(B, K, 3),
                rel_t_future=torch.rand(B, K, generator=g),
                mask_past=torch.rand(B, K, L, L, generator=g) > 0.5, mask_future=torch.rand(B, K, L, L, generator=g) > 0.5)


def _call_ac(m, d):
    return m(d["x"], d["t"], d["actions"], d["rel_t"], d["context"], future=d["future"], actions_inv=d["actions_inv"],
             rel_t_future=d["rel_t_future"], mask_past=d["mask_past"], mask_future=d["mask_future"])


def _row(metric, config, path, sec, flops, peak_bf16, peak_fp32, **extra):
    gf = flops / sec / 1e9
    peak = peak_bf16 if path.startswith("fast") else peak_fp32
    return dict(metric=metric, config=config, path=path, value=sec * 1e3, unit="ms/step", gflops=gf,
                frac_peak=gf / peak, peak="bf16" if path.startswith("fast") else "fp32", **extra)


def psnr(a, b, peak=2.0):
    mse = (a - b).pow(2).mean().item()
    return float("inf") if mse == 0 else 10 * math.log10(peak ** 2 / mse)


def run(quick: bool = False) -> list[dict]:
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    repeats = 2 if quick else 3
    do_compile = os.environ.get("DRNWM_BENCH_COMPILE") == "1"
    threads = int(os.environ.get("DRNWM_BENCH_THREADS", "1"))
    torch.set_num_threads(threads)  # on a shared 2-core machine, 2 OpenMP threads stall on each other
    rows = []
    peak_fp32, peak_bf16 = matmul_gflops(torch.float32), matmul_gflops(torch.bfloat16)
    rows += [dict(metric="matmul 2048^3", config="fp32", path="-", value=peak_fp32, unit="GFLOP/s"),
             dict(metric="matmul 2048^3", config="bf16", path="-", value=peak_bf16, unit="GFLOP/s")]

    # --- CDiT-S/2 steps -------------------------------------------------------------------------
    cfg = cdit_config("CDiT-S/2")
    cdit = _randomize(CDiT(cfg))
    fast = FastModel(cdit)
    fastc = FastModel(cdit, compile=True) if do_compile else None
    times = {}
    for B in ([1] if quick else [1, 8]) + [3]:
        x, t, y, xc, rt = _cdit_inputs(cfg, B, g)
        fl = step_flops(cfg, B)
        with torch.no_grad():
            ref = cdit(x, t, y, xc, rt)
            s32 = _median_time(lambda: cdit(x, t, y, xc, rt), repeats)
        out = fast(x, t, y, xc, rt)
        sf = _median_time(lambda: fast(x, t, y, xc, rt), repeats)
        err = ((out - ref).pow(2).mean() / ref.pow(2).mean()).sqrt().item()
        times[("cdit", B, "fp32")], times[("cdit", B, "fast")] = s32, sf
        rows.append(_row("CDiT-S/2 step", f"batch {B}", "fp32", s32, fl, peak_bf16, peak_fp32))
        rows.append(_row("CDiT-S/2 step", f"batch {B}", "fast bf16", sf, fl, peak_bf16, peak_fp32,
                         speedup=s32 / sf, rel_rms_err=err))
        if fastc is not None:
            fastc.clear_cache()
            t0 = time.perf_counter()
            fastc(x, t, y, xc, rt)
            ctime = time.perf_counter() - t0
            sc = _median_time(lambda: fastc(x, t, y, xc, rt), repeats)
            times[("cdit", B, "fastc")] = sc
            rows.append(_row("CDiT-S/2 step", f"batch {B}", "fast bf16+compile", sc, fl, peak_bf16, peak_fp32,
                             speedup=s32 / sc, first_call_s=ctime, compiled=fastc.compiled))

    # --- AC-DiT-S/2 chunk step vs CDiT step over the same target tokens (batch 3) ------------------
    ac = _randomize(ACDiT(cfg))
    d = _acdit_inputs(cfg, 1, 3, g)
    fl = step_flops(cfg, 1, K=3, future=True, chunk_attn=True)
    with torch.no_grad():
        a32 = _median_time(lambda: _call_ac(ac, d), repeats)
    fa = FastModel(ac)
    af = _median_time(lambda: _call_ac(fa, d), repeats)
    rows.append(_row("AC-DiT-S/2 chunk step K=3 masks", "batch 1", "fp32", a32, fl, peak_bf16, peak_fp32,
                     ratio_vs_cdit=a32 / times[("cdit", 3, "fp32")],
                     flop_ratio=fl / step_flops(cfg, 3)))
    rows.append(_row("AC-DiT-S/2 chunk step K=3 masks", "batch 1", "fast bf16", af, fl, peak_bf16, peak_fp32,
                     ratio_vs_cdit=af / times[("cdit", 3, "fast")], speedup=a32 / af))
    if do_compile:
        fac = FastModel(ac, compile=True)
        _call_ac(fac, d)
        acc = _median_time(lambda: _call_ac(fac, d), repeats)
        rows.append(_row("AC-DiT-S/2 chunk step K=3 masks", "batch 1", "fast bf16+compile", acc, fl, peak_bf16,
                         peak_fp32, ratio_vs_cdit=acc / times[("cdit", 3, "fastc")], speedup=a32 / acc))
    del cdit, fast, fastc, ac, fa

    # --- 16 s anchor rollout with AC-DiT-tiny + fp32-vs-fast agreement on synthetic frames ----------
    rows += _rollout_rows(quick)
    for r in rows:
        r["threads"] = threads
    return rows


def _world_frames(n: int, size: int):
    from drnwm.world.scene import World, default_camera

    world = World.from_seed(0)
    poses = world.sample_trajectory(n, rng=__import__("numpy").random.default_rng(0))
    rgb = world.render_many(poses, default_camera(size))[0]
    return torch.from_numpy(rgb).float().permute(0, 3, 1, 2) / 127.5 - 1 if rgb.dtype.kind == "u" else \
        torch.from_numpy(rgb).float().permute(0, 3, 1, 2) * 2 - 1


def _rollout_rows(quick: bool) -> list[dict]:
    cfg = cdit_config("CDiT-tiny")
    ac = _randomize(ACDiT(cfg), std=0.05, seed=1)
    steps, n_anchor, K = (10 if quick else 25), 16, 3
    sampler = make_sampler("ddim", steps)
    frames = _world_frames(5, cfg.input_size)                 # synthetic-world context
    ctx = frames[None, :4]                                    # (1, 4, 3, 16, 16)
    g = torch.Generator().manual_seed(3)
    anchor_noise = torch.randn(n_anchor, 1, 1, 3, cfg.input_size, cfg.input_size, generator=g)
    chunk_noise = torch.randn(n_anchor, K, 3, cfg.input_size, cfg.input_size, generator=g)
    act = torch.randn(n_anchor, K, 3, generator=g) * 0.3
    rel = torch.arange(1, K + 1).float()[None].expand(n_anchor, K) / 128

    def rollout(model_call, fast_sampler):
        history = ctx
        anchors = []
        for i in range(n_anchor):  # anchors depend on the previous ones: sequential, K = 1, no future
            cond = dict(actions=act[i:i + 1, :1] * 4, rel_t=torch.full((1, 1), (K + 1) / 128), context=history)
            a = (fast_sampler.sample(anchor_noise[i], **cond) if fast_sampler is not None else
                 sampler.sample(lambda x, t: model_call(x, t, cond), anchor_noise[i]))[:, 0]
            anchors.append(a)
            history = torch.cat([history[:, 1:], a[:, None]], dim=1)
        anchors = torch.cat(anchors)                                   # (16, 3, S, S)
        starts = ctx.expand(n_anchor, -1, -1, -1, -1).contiguous()  # same cost as each chunk's own context
        ccond = dict(actions=act, rel_t=rel, context=starts, future=anchors, actions_inv=-act,
                     rel_t_future=rel - (K + 1) / 128)
        if fast_sampler is not None:  # the 16 independent chunks in one memory-aware batch set
            chunks = fast_sampler.sample(chunk_noise, **ccond)
        else:                         # plain path: one chunk at a time
            chunks = torch.cat([sampler.sample(lambda x, t, i=i: model_call(
                x, t, {k: v[i:i + 1] for k, v in ccond.items()}), chunk_noise[i:i + 1]) for i in range(n_anchor)])
        return anchors, chunks

    def plain_call(x, t, cond):
        with torch.no_grad():
            return ac(x, t, cond["actions"], cond["rel_t"], cond["context"],
                      **{k: v for k, v in cond.items() if k not in ("actions", "rel_t", "context")})

    fs = FastSampler(ac, sampler)
    t0 = time.perf_counter()
    ref_a, ref_c = rollout(plain_call, None)
    t32 = time.perf_counter() - t0
    t0 = time.perf_counter()
    fa, fc = rollout(None, fs)
    tf = time.perf_counter() - t0
    n_evals = steps * (n_anchor + n_anchor)
    clip = lambda z: z.clamp(-1, 1)  # noqa: E731  (pixel tokenizer decode)
    return [
        dict(metric="16 s anchor rollout (AC-DiT-tiny, 64 frames)", config=f"ddim {steps}", path="fp32",
             value=t32, unit="s", ms_per_model_call=t32 / n_evals * 1e3),
        dict(metric="16 s anchor rollout (AC-DiT-tiny, 64 frames)", config=f"ddim {steps}",
             path="fast bf16 + batched chunks", value=tf, unit="s", speedup=t32 / tf),
        dict(metric="PSNR fast vs fp32 samples (synthetic world ctx)", config="anchors", path="fast bf16",
             value=psnr(clip(fa), clip(ref_a)), unit="dB"),
        dict(metric="PSNR fast vs fp32 samples (synthetic world ctx)", config="chunks", path="fast bf16",
             value=psnr(clip(fc), clip(ref_c)), unit="dB",
             latent_mse=(fc - ref_c).pow(2).mean().item(),
             rel_latent_mse=((fc - ref_c).pow(2).mean() / ref_c.pow(2).mean()).item()),
    ]
