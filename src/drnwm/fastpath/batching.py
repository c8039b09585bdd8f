"""Memory-aware batched sampling across rollout cases, anchors, chunks and CEM candidates.

Each item is one sample (a CDiT target, or an AC-DiT chunk of K frames) with its own noise and
conditioning; items are stacked on dim 0, split into batches that fit a memory budget, and each
batch is run through the whole reverse process once. With a deterministic sampler (DDIM, eta 0)
the result does not depend on the split.
"""

from __future__ import annotations

import os
from typing import Iterator

import torch
from tqdm.auto import tqdm

from drnwm.diffusion.samplers import Sampler, make_sampler
from drnwm.fastpath.fast import FastModel
from drnwm.models.cdit import CDiTConfig


def activation_bytes_per_sample(cfg: CDiTConfig, K: int = 1, future: bool = False, masked: bool = False,
                                dtype: torch.dtype = torch.bfloat16) -> int:
    """Upper estimate of the memory one sample needs during a no-grad denoising step.

    Counted in elements from the config (per frame of the sample): the cached step-invariant tensors
    (context tokens N*L*D, anchor tokens L*D), the residual stream and its LayerNorm/modulate
    temporaries (4*L*D), q/k/v and the attention output (4*L*D), the modulated context and its
    K/V (+ the bias-key concatenation: 5*N*L*D), the MLP hidden pair (2*L*f), additive masks
    (L*(N*L+1) [+ L*(L+1) with the anchor]) and the fp32 sampler state and output (3*C*H*W fp32).
    Only one block's temporaries live at a time (no grad), so depth does not enter.
    """
    L, D, N = cfg.num_patches, cfg.hidden_size, cfg.context_size
    f = int(D * cfg.mlp_ratio)
    el = N * L * D + 4 * L * D + 4 * L * D + 5 * N * L * D + 2 * L * f
    if future:
        el += L * D + 3 * L * D  # anchor tokens, modulated anchor, its K/V
    if masked:
        el += L * (N * L + 1) + (L * (L + 1) if future else 0)
    item = torch.empty((), dtype=dtype).element_size()
    state = 3 * cfg.out_channels * cfg.input_size ** 2 * 4
    return int(K * (el * item + state))


def available_memory_bytes(device: torch.device | str = "cpu") -> int:
    """Free memory of the device (CUDA: mem_get_info; CPU: MemAvailable from /proc/meminfo)."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def plan_batches(n_items: int, bytes_per_item: int, budget_bytes: int, max_batch: int | None = None) -> list[slice]:
    """Split range(n_items) into consecutive slices of at most budget_bytes // bytes_per_item items
    (at least 1, at most max_batch); every item is covered exactly once, sizes differ by <= 1."""
    if n_items <= 0:
        return []
    cap = max(1, budget_bytes // max(1, bytes_per_item))
    if max_batch is not None:
        cap = max(1, min(cap, max_batch))
    n_batches = -(-n_items // cap)
    base, extra = divmod(n_items, n_batches)
    out, start = [], 0
    for i in range(n_batches):
        size = base + (1 if i < extra else 0)
        out.append(slice(start, start + size))
        start += size
    return out


def _slice(v, s: slice):
    return v[s] if isinstance(v, torch.Tensor) else v


class FastSampler:
    """Batched, memory-aware sampling with a FastModel.

    Args:
        model: a CDiT / ACDiT (wrapped in FastModel with `dtype`/`compile`) or a FastModel.
        sampler: a `drnwm.diffusion` Sampler, or its kind ("ddim" / "ddpm") with `steps`.
        memory_budget: bytes for one batch's activations (default: 1/4 of the free memory).
        max_batch: optional cap on the batch size.

    `sample(noise, **cond)`: noise (B, C, H, W) (CDiT) or (B, K, C, H, W) (AC-DiT), cond the model's
    forward keywords (CDiT: y, x_cond, rel_t[, context_tokens, cross_mask]; AC-DiT: actions, rel_t,
    context, future, actions_inv, rel_t_future, mask_past, mask_future), every tensor with the same
    leading B. Returns x0 (fp32) of the noise's shape.
    """

    def __init__(self, model, sampler: Sampler | str = "ddim", steps: int = 50, dtype: torch.dtype = torch.bfloat16,
                 compile: bool = False, memory_budget: int | None = None, max_batch: int | None = None):
        self.model = model if isinstance(model, FastModel) else FastModel(model, dtype=dtype, compile=compile)
        self.sampler = make_sampler(sampler, steps) if isinstance(sampler, str) else sampler
        self.memory_budget = memory_budget
        self.max_batch = max_batch

    def batches(self, noise: torch.Tensor, cond: dict) -> list[slice]:
        m = self.model
        K = noise.shape[1] if m.is_acdit else 1
        future = m.is_acdit and cond.get("future") is not None
        masked = cond.get("mask_past") is not None or cond.get("cross_mask") is not None
        per = activation_bytes_per_sample(m.cfg, K, future, masked, m.dtype)
        budget = self.memory_budget if self.memory_budget is not None else available_memory_bytes(m.device) // 4
        return plan_batches(noise.shape[0], per, budget, self.max_batch)

    def iter_batches(self, noise, cond) -> Iterator[tuple[slice, torch.Tensor, dict]]:
        for s in self.batches(noise, cond):
            yield s, noise[s], {k: _slice(v, s) for k, v in cond.items()}

    @torch.no_grad()
    def sample(self, noise: torch.Tensor, generator: torch.Generator | None = None, progress: bool = False,
               **cond) -> torch.Tensor:
        m = self.model
        out = torch.empty(noise.shape, dtype=torch.float32, device=noise.device)
        batches = list(self.iter_batches(noise, cond))
        for s, nz, cb in tqdm(batches, disable=not progress or len(batches) < 2, desc="batches", leave=False):
            if m.is_acdit:
                def model_fn(x, t, cb=cb):
                    return m(x, t, cb.get("actions"), cb["rel_t"], cb.get("context"),
                             **{k: v for k, v in cb.items() if k not in ("actions", "rel_t", "context")})
            else:
                def model_fn(x, t, cb=cb):
                    return m(x, t, cb.get("y"), cb.get("x_cond"), cb["rel_t"],
                             **{k: v for k, v in cb.items() if k not in ("y", "x_cond", "rel_t")})
            g = generator[s] if isinstance(generator, (list, tuple)) else generator  # one per sample: sliced
            out[s] = self.sampler.sample(model_fn, nz.float(), generator=g, progress=progress)
            m.clear_cache()
        return out
