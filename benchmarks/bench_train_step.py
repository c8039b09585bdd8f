"""One training step of the base world model (configs/synthetic-base-cdit.yaml's CDiT), fp32 vs
bf16 on this CPU's matrix units, with the achieved GFLOP/s against the matmul peak measured in the
same run.

    python benchmarks/run.py train_step [--quick]

Variants, timed in interleaved rounds (the machine's speed drifts; medians are reported):
- fp32: the model and the step in fp32;
- bf16 autocast: fp32 master weights, matmuls in bf16 (torch.autocast("cpu")), what
  `train.cpu_bf16=true` does;
- bf16 autocast + torch.compile (inductor) of the model.
The step = forward + x0 loss + backward + AdamW, on random tensors of the config's shapes (batch 32),
so data loading is not counted. FLOPs per step come from torch.utils.flop_counter on the fp32 step.
"""

from __future__ import annotations

import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))


def _peak_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 3) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9


def _make(batch: int):
    from drnwm.diffusion import GaussianDiffusion
    from drnwm.models import CDiT, cdit_config

    cfg = cdit_config("CDiT-tiny", input_size=16, in_channels=48, patch_size=2, hidden_size=192, depth=6,
                      num_heads=6, context_size=4, learn_sigma=False, concat_context=True, rel_t_scale=1.0)
    g = torch.Generator().manual_seed(0)
    data = dict(x0=torch.rand(batch, 48, 16, 16, generator=g) * 2 - 1,
                ctx=torch.rand(batch, 4, 48, 16, 16, generator=g) * 2 - 1,
                y=torch.randn(batch, 3, generator=g), rel_t=torch.randint(1, 17, (batch,), generator=g).float(),
                t=torch.randint(0, 1000, (batch,), generator=g), noise=torch.randn(batch, 48, 16, 16, generator=g))
    return CDiT(cfg), GaussianDiffusion(prediction="x0"), data


def _step_fn(model, diffusion, data, bf16: bool):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else nullcontext

    def step() -> float:
        with ctx():
            out = diffusion.training_losses(lambda x, t: model(x, t, data["y"], data["ctx"], data["rel_t"]),
                                            data["x0"], data["t"], noise=data["noise"])
            loss = out["loss"].float().mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        return float(loss)

    return step


def run(quick: bool) -> list[dict]:
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    batch = 8 if quick else 32
    rounds, reps = (2, 1) if quick else (5, 3)
    model, diffusion, data = _make(batch)
    with FlopCounterMode(display=False) as fc:
        _step_fn(model, diffusion, data, False)()
    flops = fc.get_total_flops()

    variants = {}
    for name, bf16, comp in (("fp32", False, False), ("bf16 autocast", True, False),
                             ("bf16 autocast + compile", True, True)):
        m, d, x = _make(batch)
        if comp:
            m = torch.compile(m)
        fn = _step_fn(m, d, x, bf16)
        t0 = time.perf_counter()
        fn()  # warm-up (compiles)
        variants[name] = dict(fn=fn, first_s=time.perf_counter() - t0, times=[])
    peaks = {"fp32": [], "bf16": []}
    for _ in range(rounds):
        peaks["fp32"].append(_peak_gflops(torch.float32))
        peaks["bf16"].append(_peak_gflops(torch.bfloat16))
        for v in variants.values():
            t0 = time.perf_counter()
            for _ in range(reps):
                v["fn"]()
            v["times"].append((time.perf_counter() - t0) / reps)
    peak = {k: statistics.median(v) for k, v in peaks.items()}
    base = statistics.median(variants["fp32"]["times"])
    rows = []
    for name, v in variants.items():
        t = statistics.median(v["times"])
        ref = peak["bf16"] if "bf16" in name else peak["fp32"]
        rows.append({"variant": name, "batch": batch, "step_ms": round(1e3 * t, 1),
                     "samples_per_s": round(batch / t, 1), "speedup_vs_fp32": round(base / t, 2),
                     "gflop_per_step": round(flops / 1e9, 1), "achieved_gflops": round(flops / t / 1e9, 1),
                     "peak_gflops": round(ref, 1), "pct_of_peak": round(100 * flops / t / 1e9 / ref, 1),
                     "first_step_s": round(v["first_s"], 1), "threads": torch.get_num_threads()})
    return rows


if __name__ == "__main__":
    for r in run("--quick" in sys.argv):
        print(r)
