"""bf16 vs fp32 on this CPU: one Linear, and one denoising step of the shipped synthetic-ae-cdit
through the model (fp32) and through `FastModel` (bf16), at batch 4 and 48.

Why: the fast path and `train.cpu_bf16` pay off only where the CPU has bf16 matrix instructions
(AVX512-BF16 / AMX); without them bf16 is emulated and several times slower
(`drnwm.utils.hardware.cpu_has_native_bf16`, docs/inference.md). Threads: torch's default
(`OMP_NUM_THREADS` / `torch.set_num_threads` decide); the row says how many.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import torch

CKPT = Path(__file__).resolve().parents[1] / "src" / "drnwm" / "assets" / "checkpoints" / "synthetic-ae-cdit"


def _ms(fn, repeats: int) -> float:
    fn()
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1000


def run(quick: bool = False) -> list[dict]:
    from drnwm.fastpath import FastModel
    from drnwm.models import from_pretrained
    from drnwm.utils.hardware import cpu_has_native_bf16

    reps = 2 if quick else 5
    native, threads = cpu_has_native_bf16(), torch.get_num_threads()
    rows = []
    with torch.no_grad():
        for dt in (torch.float32, torch.bfloat16):
            a, w = torch.randn(3072, 192, dtype=dt), torch.randn(576, 192, dtype=dt)
            ms = _ms(lambda: torch.nn.functional.linear(a, w), reps * 4)
            rows.append({"metric": f"linear 3072x192 @ 192x576 {str(dt)[6:]}", "value": ms, "unit": "ms",
                         "gflop_s": 2 * 3072 * 192 * 576 / ms / 1e6, "threads": threads, "native_bf16": native})
        model, _ = from_pretrained(CKPT)
        model = model.float().eval()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fast = FastModel(model)
        for b in (4,) if quick else (4, 48):
            x, t, y = torch.randn(b, 8, 16, 16), torch.full((b,), 500), torch.randn(b, 3)
            ctx, rel_t = torch.randn(b, 4, 8, 16, 16), torch.ones(b)
            for name, fn in (("fp32 model", lambda: model(x, t, y, ctx, rel_t)),
                             ("FastModel bf16", lambda: fast(x, t, y, ctx, rel_t))):
                rows.append({"metric": f"synthetic-ae-cdit step, batch {b}, {name}", "value": _ms(fn, reps),
                             "unit": "ms", "threads": threads, "native_bf16": native})
    return rows
