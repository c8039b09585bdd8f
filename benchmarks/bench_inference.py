"""Fast inference benchmark (CPU): the fp32 model vs the fast path (bf16 weights/activations, cached
step-invariant work, prepared masks) in eager mode and compiled (torch.compile/inductor with frozen
weights and the compile-only kernels of `drnwm.fastpath.kernels`) on

- NWM-equivalent CDiT-S/2 denoising steps (224 px -> 4x28x28 latents, 4 context frames), batch 1, 8;
- an AC-DiT-S/2 chunk step (K = 3 targets, epipolar masks, every gate non-zero as in a trained
  model) vs a CDiT-S/2 step over the same number of target tokens (batch 3), timed together;
- a full 16 s anchor rollout (64 frames at 4 Hz: 16 anchors generated one after another, then the
  16 chunks of 3 frames between them, DDIM 25) with the shipped, trained AC-DiT-tiny checkpoint
  (`synthetic-tiny-acdit`, pixel tokenizer): fp32 = one chunk at a time, fast = the 16 chunks batched;
- the agreement of fast-path and fp32 samples of that rollout from the same noise, synthetic-world
  context frames, PSNR after decoding on [-1, 1].

GFLOP/s use `drnwm.fastpath.step_flops` (analytic, from the config; 2 FLOPs per MAC of every
matmul/conv plus attention QK^T and PV). The bf16 / fp32 peaks are 2048^3 matmuls timed in the same
rounds as the model steps (each round runs every variant once, in turn; medians over the rounds), so a
slower or faster moment of the machine moves both. Weights of the S/2 models are random (timing does
not depend on them). Environment: DRNWM_BENCH_THREADS (default: all cores), DRNWM_BENCH_COMPILE=0
to skip the compiled rows (compiling S/2 takes ~20-60 s per shape here; --quick skips them too),
DRNWM_BENCH_DEVICE=cuda to run everything on a GPU (timings synchronise the device; there SDPA picks
its flash / memory-efficient bf16 kernels itself). `benchmarks/gpu_check.sh` is the prepared
one-shot GPU run.
"""

from __future__ import annotations

import math
import os
import statistics
import time

import torch

from drnwm.diffusion import make_sampler
from drnwm.fastpath import FastModel, FastSampler, step_flops
from drnwm.models import ACDiT, CDiT, cdit_config


PEAK_N = 2048


DEVICE = torch.device(os.environ.get("DRNWM_BENCH_DEVICE", "cpu"))


def _sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


def _timed(fn):
    """(seconds, result) of one call, the device synchronised around it."""
    _sync()
    t0 = time.perf_counter()
    out = fn()
    _sync()
    return time.perf_counter() - t0, out


def _to_device(obj):
    """A tensor, or a tuple / dict of them, moved to the benchmark device."""
    if isinstance(obj, torch.Tensor):
        return obj.to(DEVICE)
    if isinstance(obj, tuple):
        return tuple(_to_device(o) for o in obj)
    if isinstance(obj, dict):
        return {k: _to_device(v) for k, v in obj.items()}
    return obj


def _interleaved(fns: dict, rounds: int) -> dict:
    """Median seconds of each callable over `rounds` rounds; every round runs each once, in turn
    (after one warm-up call each), so the variants see the same state of the machine. Two peak
    matmuls (bf16, fp32) are added to every round: the result has 'peak bf16' / 'peak fp32' in GFLOP/s."""
    n = PEAK_N if DEVICE.type == "cpu" else 8192  # a GPU needs a larger product to reach its peak
    a16 = torch.randn(n, n, dtype=torch.bfloat16, device=DEVICE)
    b16 = torch.randn(n, n, dtype=torch.bfloat16, device=DEVICE)
    a32, b32 = a16.float(), b16.float()
    fns = {**fns, "peak bf16": lambda: a16 @ b16, "peak fp32": lambda: a32 @ b32}
    times = {k: [] for k in fns}
    with torch.no_grad():
        for f in fns.values():
            f()
        for _ in range(rounds):
            for k, f in fns.items():
                _sync()
                t0 = time.perf_counter()
                f()
                _sync()
                times[k].append(time.perf_counter() - t0)
    out = {k: statistics.median(v) for k, v in times.items()}
    for k in ("peak bf16", "peak fp32"):
        out[k] = 2 * n ** 3 / out[k] / 1e9
    return out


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
    return model.eval().to(DEVICE)


def _cdit_inputs(cfg, B, g):
    S, C = cfg.input_size, cfg.in_channels
    return _to_device((torch.randn(B, C, S, S, generator=g), torch.full((B,), 500), torch.randn(B, 3, generator=g),
                       torch.randn(B, cfg.context_size, C, S, S, generator=g), torch.rand(B, generator=g)))


def _acdit_inputs(cfg, B, K, g):
    S, C, L = cfg.input_size, cfg.in_channels, cfg.num_patches
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return _to_device(dict(x=r(B, K, C, S, S), t=torch.full((B,), 500), actions=r(B, K, 3), rel_t=torch.rand(B, K, generator=g),
                context=r(B, cfg.context_size, C, S, S), future=r(B, C, S, S), actions_inv=r(B, K, 3),
                rel_t_future=torch.rand(B, K, generator=g),
                mask_past=torch.rand(B, K, L, L, generator=g) > 0.5, mask_future=torch.rand(B, K, L, L, generator=g) > 0.5))


def _call_ac(m, d):
    return m(d["x"], d["t"], d["actions"], d["rel_t"], d["context"], future=d["future"], actions_inv=d["actions_inv"],
             rel_t_future=d["rel_t_future"], mask_past=d["mask_past"], mask_future=d["mask_future"])


def psnr(a, b, peak=2.0):
    mse = (a - b).pow(2).mean().item()
    return float("inf") if mse == 0 else 10 * math.log10(peak ** 2 / mse)


def run(quick: bool = False) -> list[dict]:
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    rounds = 3 if quick else 7
    do_compile = not quick and os.environ.get("DRNWM_BENCH_COMPILE", "1") != "0"
    threads = int(os.environ.get("DRNWM_BENCH_THREADS", str(os.cpu_count() or 1)))
    torch.set_num_threads(threads)
    if DEVICE.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False  # the fp32 rows are fp32
    rows, peaks = [], []

    def add_rows(metric, config, t, flops, names, ref_out=None, outs=None, **extra):
        """One row per path of a timed group (names: path -> key in t)."""
        peak16, peak32 = t["peak bf16"], t["peak fp32"]
        peaks.append((peak16, peak32))
        base = t[names["fp32"]]
        for path, key in names.items():
            sec = t[key]
            gf = flops / sec / 1e9
            row = dict(metric=metric, config=config, path=path, value=sec * 1e3, unit="ms/step", gflops=gf,
                       peak_gflops=peak32 if path == "fp32" else peak16,
                       frac_peak=gf / (peak32 if path == "fp32" else peak16),
                       peak="fp32" if path == "fp32" else "bf16", **extra.get(path, {}))
            if path != "fp32":
                row["speedup_vs_fp32"] = base / sec
            if outs is not None and path in outs:
                o = outs[path]
                row["rel_rms_err_vs_fp32"] = ((o - ref_out).pow(2).mean() / ref_out.pow(2).mean()).sqrt().item()
            rows.append(row)

    cfg = cdit_config("CDiT-S/2")
    cdit = _randomize(CDiT(cfg))
    fast = FastModel(cdit)
    fastc = FastModel(cdit, compile=True) if do_compile else None

    def cdit_group(B):
        x, t, y, xc, rt = _cdit_inputs(cfg, B, g)
        fns = {"fp32": lambda: cdit(x, t, y, xc, rt), "fast": lambda: fast(x, t, y, xc, rt)}
        outs, first = {}, {}
        with torch.no_grad():
            ref = cdit(x, t, y, xc, rt)
        outs["fast bf16"] = fast(x, t, y, xc, rt)
        if fastc is not None:
            fastc.clear_cache()
            sec, outs["fast bf16 compiled"] = _timed(lambda: fastc(x, t, y, xc, rt))
            first["fast bf16 compiled"] = dict(first_call_s=sec, compiled=fastc.compiled)
            fns["compiled"] = lambda: fastc(x, t, y, xc, rt)
        return fns, ref, outs, first

    names = {"fp32": "fp32", "fast bf16": "fast"} | ({"fast bf16 compiled": "compiled"} if do_compile else {})
    for B in ([1] if quick else [1, 8]):
        fns, ref, outs, first = cdit_group(B)
        t = _interleaved(fns, rounds)
        add_rows("CDiT-S/2 step", f"batch {B}", t, step_flops(cfg, B), names, ref, outs, **first)

    # --- AC-DiT-S/2 chunk step and the CDiT step over the same target tokens, timed together ---------
    fns3, ref3, outs3, first3 = cdit_group(3)
    ac = _randomize(ACDiT(cfg))
    d = _acdit_inputs(cfg, 1, 3, g)
    fa = FastModel(ac)
    fns = {"cdit " + k: v for k, v in fns3.items()}
    fns |= {"ac fp32": lambda: _call_ac(ac, d), "ac fast": lambda: _call_ac(fa, d)}
    with torch.no_grad():
        ref_ac = _call_ac(ac, d)
    outs_ac = {"fast bf16": _call_ac(fa, d)}
    first_ac = {}
    if do_compile:
        fac = FastModel(ac, compile=True)
        sec, outs_ac["fast bf16 compiled"] = _timed(lambda: _call_ac(fac, d))
        first_ac["fast bf16 compiled"] = dict(first_call_s=sec, compiled=fac.compiled)
        fns["ac compiled"] = lambda: _call_ac(fac, d)
    t = _interleaved(fns, rounds)
    add_rows("CDiT-S/2 step", "batch 3", t, step_flops(cfg, 3), {p: "cdit " + k for p, k in names.items()},
             ref3, outs3, **first3)
    fl_ac = step_flops(cfg, 1, K=3, future=True, chunk_attn=True)
    ratio = {p: dict(ratio_vs_cdit_batch3=t["ac " + k] / t["cdit " + k], flop_ratio=fl_ac / step_flops(cfg, 3),
                     **first_ac.get(p, {})) for p, k in names.items()}
    add_rows("AC-DiT-S/2 chunk step K=3 masks", "batch 1", t, fl_ac, {p: "ac " + k for p, k in names.items()},
             ref_ac, outs_ac, **ratio)
    del cdit, fast, fastc, ac, fa

    rows.insert(0, dict(metric="matmul 2048^3 (median over the groups)", config="bf16", path="-",
                        value=statistics.median(p[0] for p in peaks), unit="GFLOP/s"))
    rows.insert(1, dict(metric="matmul 2048^3 (median over the groups)", config="fp32", path="-",
                        value=statistics.median(p[1] for p in peaks), unit="GFLOP/s"))
    # --- 16 s anchor rollout with the trained AC-DiT-tiny + fp32-vs-fast agreement ----------------------
    rows += _rollout_rows(quick, do_compile)
    for r in rows:
        r["threads"] = threads
        r["device"] = torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else "cpu"
    return rows


def _world_frames(n: int, size: int):
    from drnwm.synthetic.scene import World, default_camera

    world = World.from_seed(0)
    poses = world.sample_trajectory(n, rng=__import__("numpy").random.default_rng(0))
    rgb = world.render_many(poses, default_camera(size))[0]
    return torch.from_numpy(rgb).float().permute(0, 3, 1, 2) / 127.5 - 1 if rgb.dtype.kind == "u" else \
        torch.from_numpy(rgb).float().permute(0, 3, 1, 2) * 2 - 1


def _rollout_rows(quick: bool, do_compile: bool) -> list[dict]:
    from drnwm.demo import CHECKPOINTS
    from drnwm.models import from_pretrained
    from drnwm.tokenizers import build_tokenizer

    ac, config = from_pretrained(CHECKPOINTS / "synthetic-tiny-acdit", device=DEVICE)   # trained weights
    tok = build_tokenizer({k: v for k, v in config["tokenizer"].items() if k in ("name", "space_to_depth")})
    cfg = ac.cfg
    steps, n_anchor, K = (10 if quick else 25), 16, 3
    sampler = make_sampler("ddim", steps, clip_x0=tok.latent_bound)
    size = config["dataset"]["image_size"]
    ctx = tok.encode(_world_frames(4, size))[None].to(DEVICE)  # (1, 4, C, S, S) synthetic-world context
    S, C = cfg.input_size, cfg.in_channels
    g = torch.Generator().manual_seed(3)
    anchor_noise, chunk_noise, act, rel = _to_device((
        torch.randn(n_anchor, 1, 1, C, S, S, generator=g), torch.randn(n_anchor, K, C, S, S, generator=g),
        torch.randn(n_anchor, K, 3, generator=g) * 0.3, torch.arange(1, K + 1).float()[None].expand(n_anchor, K) / 128))

    def rollout(model_call, fast_sampler):
        history = ctx
        anchors = []
        for i in range(n_anchor):  # anchors depend on the previous ones: sequential, K = 1, no future
            cond = dict(actions=act[i:i + 1, :1] * 4, rel_t=torch.full((1, 1), (K + 1) / 128, device=DEVICE),
                        context=history)
            a = (fast_sampler.sample(anchor_noise[i], **cond) if fast_sampler is not None else
                 sampler.sample(lambda x, t: model_call(x, t, cond), anchor_noise[i]))[:, 0]
            anchors.append(a)
            history = torch.cat([history[:, 1:], a[:, None]], dim=1)
        anchors = torch.cat(anchors)                                   # (16, C, S, S)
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

    metric = "16 s anchor rollout (trained AC-DiT-tiny, 64 frames)"
    t32, (ref_a, ref_c) = _timed(lambda: rollout(plain_call, None))
    n_evals = steps * (n_anchor + n_anchor)
    rows = [dict(metric=metric, config=f"ddim {steps}", path="fp32", value=t32, unit="s",
                 ms_per_model_call=t32 / n_evals * 1e3)]
    variants = [("fast bf16 + batched chunks", FastSampler(ac, sampler))]
    if do_compile:
        variants.append(("fast bf16 compiled + batched chunks", FastSampler(ac, sampler, compile=True)))
    for path, fs in variants:
        extra = {}
        if fs.model.compiled:  # the first rollout compiles (two shapes: anchors and chunks)
            extra["first_rollout_s"], _ = _timed(lambda: rollout(None, fs))
        tf, (fa, fc) = _timed(lambda: rollout(None, fs))
        rows.append(dict(metric=metric, config=f"ddim {steps}", path=path, value=tf, unit="s",
                         speedup_vs_fp32=t32 / tf, **extra))
        for name, ours, ref in (("anchors", fa, ref_a), ("chunks", fc, ref_c)):
            rows.append(dict(metric="PSNR fast vs fp32 samples, decoded (synthetic-world ctx)", config=name,
                             path=path.replace(" + batched chunks", ""),
                             value=psnr(tok.decode(ours), tok.decode(ref)), unit="dB",
                             rel_latent_mse=((ours - ref).pow(2).mean() / ref.pow(2).mean()).item()))
    return rows
