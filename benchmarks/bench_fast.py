"""Plain fp32 against `--fast` (`ModelWorldModel(fast=True)`) on the demo's shapes, interleaved.

The shipped models the demo runs (src/drnwm/assets/checkpoints): the CDiT synthetic-ae-cdit-uniform-cont2
(one-shot frames: a batch of single targets) and the AC-DiT synthetic-ae-acdit-uniform-long (chunks
of K = 3 frames with the future anchor), DDIM 8 steps as in `drnwm demo`, at the demo's 4 cases and
at CEM's 32 candidates per call. One row per (model, batch, path): the median wall time of one
`generate` call (encode, every denoising step, decode), the variants timed in turn within each
repeat so that load from other processes falls on both alike. `--fast` picks its dtype from the
hardware (`drnwm.fastpath.fastest_dtype`: bf16 with native bf16 units, else fp32); the rows say
which, and how far its frames are from the plain path's.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import torch

CKPTS = Path(__file__).resolve().parents[1] / "src" / "drnwm" / "assets" / "checkpoints"
MODELS = {"CDiT": "synthetic-ae-cdit-uniform-cont2", "AC-DiT": "synthetic-ae-acdit-uniform-long"}
STEPS = 8  # the demo's DDIM steps
NUM_CONTEXT = 4


def _requests(batch: int, chunk: int | None, size: int) -> list:
    """`batch` requests on random frames: one target each (chunk None), or an AC-DiT chunk of
    `chunk` frames with its future anchor `chunk + 1` frames ahead."""
    from drnwm.geometry.se2 import relative_pose
    from drnwm.rollout.api import GenerationRequest

    g = torch.Generator().manual_seed(0)
    reqs = []
    for b in range(batch):
        ctx = torch.rand(NUM_CONTEXT, 3, size, size, generator=g) * 2 - 1
        k = chunk or 1
        rel_t = torch.arange(1, k + 1)
        rel_poses = torch.stack([0.25 * rel_t.double(), torch.zeros(k, dtype=torch.float64),
                                 0.05 * rel_t.double()], 1)
        extra = {}
        if chunk:
            ahead = chunk + 1
            anchor = torch.tensor([0.25 * ahead, 0.0, 0.05 * ahead], dtype=torch.float64)
            extra = dict(future=torch.rand(3, size, size, generator=g) * 2 - 1,
                         rel_poses_inv=relative_pose(anchor.expand(k, 3), rel_poses), rel_t_future=rel_t - ahead)
        reqs.append(GenerationRequest(ctx, rel_poses, rel_t, seed=b, meta={"case": b, "targets": rel_t.tolist()},
                                      **extra))
    return reqs


def run(quick: bool = False) -> list[dict]:
    from drnwm.fastpath import fastest_dtype
    from drnwm.rollout.model import ModelWorldModel

    repeats = 3 if quick else 10
    threads = torch.get_num_threads()
    dtype_choice = fastest_dtype("cpu")[1]
    rows = []
    for label, folder in MODELS.items():
        paths = {name: ModelWorldModel.from_pretrained(CKPTS / folder, steps=STEPS, fast=fast)
                 for name, fast in (("plain fp32", False), ("--fast", True))}
        chunk = paths["plain fp32"].trained_chunk[0] if paths["plain fp32"].supports_future else None
        for batch in (4, 32):
            reqs = _requests(batch, chunk, paths["plain fp32"].image_size[0])
            times = {name: [] for name in paths}
            frames = {}
            with torch.no_grad():
                for name, wm in paths.items():  # warm-up, and the frames compared below
                    frames[name] = torch.stack(wm.generate(reqs))
                for _ in range(repeats):
                    for name, wm in paths.items():
                        t0 = time.perf_counter()
                        wm.generate(reqs)
                        times[name].append(time.perf_counter() - t0)
            plain = statistics.median(times["plain fp32"])
            diff = float((frames["--fast"] - frames["plain fp32"]).abs().max())
            for name, ts in times.items():
                med = statistics.median(ts)
                rows.append({"metric": f"{label} generate, batch {batch}, {name}", "value": med * 1000, "unit": "ms",
                             "min_ms": min(ts) * 1000, "vs_plain": med / plain, "repeats": repeats,
                             "frames_per_call": batch * (chunk or 1), "threads": threads,
                             "max_abs_diff_vs_plain": diff if name == "--fast" else 0.0,
                             "fast_dtype": dtype_choice if name == "--fast" else "fp32"})
    return rows
