"""The fast inference path for CDiT / AC-DiT: step-invariant work done once per sample, prepared
attention masks, the kernels of `drnwm.fastpath.kernels`, optional torch.compile, and bf16 weights
and activations where the hardware computes bf16 natively (`fastest_dtype`; fp32 elsewhere).

The models own the math: `model.prepare(*cond)` computes everything invariant across denoising
steps and `model.step(x, t, prepared)` one step (`forward` is the two in a row). `FastModel` only
casts (a bf16 copy, inputs and prepared tensors in the compute dtype, masks made additive), caches
`prepare`'s result while the conditioning tensors are the same, and compiles `model.core` (the
blocks and the final layer).

`FastModel(model)` is a drop-in callable with the wrapped model's `forward` signature (CDiT:
`(x, t, y, x_cond, rel_t, context_tokens=None, cross_mask=None)`; AC-DiT: `(x, t, actions, rel_t,
context, future=None, actions_inv=None, rel_t_future=None, mask_past=None, mask_future=None, ...)`).
A sampler calls it once per denoising step with the same conditioning tensors; everything that does
not depend on (x_t, t) is computed on the first call and reused while the conditioning tensors are
the same data (memory, layout and in-place version checked). Input x_t and the output stay fp32.

What is invariant across denoising steps (proof in docs/inference.md):
- context tokens: patch embedding + pos rows + LayerNorm(no affine) of x_cond (`embed_context`);
- the anchor tokens: patch embedding + future_pos_embed + LayerNorm (`embed_future`);
- time_embedder(rel_t), y_embedder(y) and (AC-DiT) inv_y_embedder(actions_inv),
  future_time_embedder(rel_t_future): only c's t_embedder(t) term changes per step;
- the attention masks (prepared once as additive masks in the compute dtype);
- the AC-DiT branches whose gate is exactly zero (FA with gate_fut == 0, TA with gate_chunk == 0,
  the inverse conditioning with gamma_cond == 0) add exactly 0: they are skipped.
NOT invariant: every block's modulation (it is a function of c, hence of t), and therefore the
cross-attention K/V of the context and of the anchor (they are projections of
modulate(ctx, shift(c), scale(c))), and in AC-DiT these also differ between the K frames of a
chunk (c carries each frame's action and rel_t), so they are computed per step and per frame.
"""

from __future__ import annotations

import copy
import inspect
import logging
import warnings

import torch
import torch.nn as nn

from drnwm.fastpath.kernels import install_fast_kernels, split_bias_mask
from drnwm.models.attention_masks import ensure_nonempty_rows
from drnwm.utils.hardware import cpu_has_native_bf16, slow_bf16_warning

log = logging.getLogger(__name__)

# Small per-sample MLPs on sinusoidal features: kept in fp32 (cheap, and bf16 would alias the
# features of large timesteps / small action differences).
FP32_MODULES = ("t_embedder", "time_embedder", "y_embedder", "inv_y_embedder", "future_time_embedder")
FP32_PARAMS = ("gamma_cond",)


def fastest_dtype(device: torch.device | str) -> tuple[torch.dtype, str]:
    """(compute dtype, why) of the fast path on `device`: bf16 where the hardware has bf16 matrix
    units (a CUDA GPU of compute capability 8.0 or later; a CPU with AVX512-BF16 / AMX), fp32
    elsewhere, where bf16 matmuls are emulated and several times slower than fp32
    (docs/inference.md). The reason is what `ModelWorldModel.notes` reports."""
    device = torch.device(device)
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        if major >= 8:
            return torch.bfloat16, f"bf16 (CUDA, compute capability {major}.{minor}: native bf16)"
        return torch.float32, (f"fp32 (CUDA compute capability {major}.{minor} has no native bf16 matrix units: "
                               "bf16 would be emulated)")
    if device.type == "cpu":
        if cpu_has_native_bf16():
            return torch.bfloat16, "bf16 (this CPU has bf16 matrix instructions: AVX512-BF16 / AMX)"
        return torch.float32, ("fp32 (this CPU has no bf16 matrix instructions, no AVX512-BF16 / AMX: bf16 would "
                               "be emulated and several times slower)")
    return torch.float32, f"fp32 (no native bf16 known for {device.type} devices)"


def cast_for_inference(model: nn.Module, dtype: torch.dtype = torch.bfloat16) -> nn.Module:
    """A frozen eval copy of `model` with every weight in `dtype` except the conditioning embedders
    (FP32_MODULES) and gamma_cond, which stay fp32. The original model is not touched."""
    fast = copy.deepcopy(model).eval().requires_grad_(False)
    keep = {id(p) for name in FP32_MODULES if hasattr(fast, name) for p in getattr(fast, name).parameters()}
    keep |= {id(getattr(fast, n)) for n in FP32_PARAMS if hasattr(fast, n)}
    for p in fast.parameters():
        if id(p) not in keep:
            p.data = p.data.to(dtype)
    return fast


def additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, Lq, Lk) bool (True = attend) -> (B, 1, Lq, Lk) additive mask (0 / -inf) in `dtype`.

    SDPA converts a boolean mask to exactly this on every call (CPU); doing it once per sample
    saves that per block and per step. All-False rows are opened first (no NaN)."""
    mask = ensure_nonempty_rows(mask.bool())
    zero = torch.zeros((), dtype=dtype, device=mask.device)
    return torch.where(mask, zero, torch.tensor(float("-inf"), dtype=dtype, device=mask.device)).unsqueeze(1)


def _signature(z):
    """What identifies a conditioning tensor across calls: its memory, layout and in-place version.
    A fresh view of the same data (e.g. `y[:, None]` built in every model_fn call) matches; the
    cache keeps a reference to the tensor, so its memory cannot be reused by another one meanwhile."""
    if not isinstance(z, torch.Tensor):
        return z  # None, or a plain value such as the chunk length
    return (z.data_ptr(), tuple(z.shape), z.stride(), z.dtype, z.device, z._version)


_COMPUTE_DTYPE_INPUTS = ("x_cond", "context", "future", "context_tokens", "future_tokens")  # cast to dtype
_PREPARED_TOKENS = ("ctx", "fut")
_PREPARED_MASKS = ("cross_mask", "fut_mask")


class FastModel:
    """Inference wrapper of a CDiT or AC-DiT (see the module docstring).

    Args:
        model: a CDiT or ACDiT (fp32). It is copied; the copy is cast and frozen.
        dtype: compute dtype: torch.bfloat16, torch.float32 (the caching and kernels without the
            cast), or "auto": the fastest the model's device has (`fastest_dtype`; what `--fast`
            uses; in eager fp32 without `fast_kernels`). `dtype_choice` says which, and why.
        compile: run the blocks through torch.compile (inductor, with weight freezing: constant
            weights let inductor pre-pack them for oneDNN matmuls with the bias fused in);
            falls back to eager with a warning when compilation fails or is unavailable.
        skip_zero_gates: skip AC-DiT branches whose gate is exactly zero (exact: they add 0).
        fast_kernels: use `drnwm.fastpath.kernels` (TA without SDPA; when compiled also the bias key
            folded in by log-sum-exp and the exp-form GELU); False keeps the model's own code.
        compiled_kernels: force the compile-only kernels on or off (default: on when compiling,
            where their elementwise work fuses; in eager the separate passes cost more than they save).
    """

    def __init__(self, model: nn.Module, dtype: torch.dtype | str = torch.bfloat16, compile: bool = False,
                 skip_zero_gates: bool = True, fast_kernels: bool = True, compiled_kernels: bool | None = None):
        self.is_acdit = hasattr(model, "ac_cfg")
        if dtype == "auto":
            dtype, self.dtype_choice = fastest_dtype(next(model.parameters()).device)
            # in eager fp32 the frame-major chunk attention is slower than the model's own SDPA one
            # (benchmarks/bench_fast.py); its other eager kernels are the model's math as it is
            fast_kernels = fast_kernels and (dtype != torch.float32 or compile)
        elif isinstance(dtype, torch.dtype):
            self.dtype_choice = f"{str(dtype).removeprefix('torch.')} (as asked)"
        else:
            raise ValueError(f"FastModel dtype must be a torch.dtype or 'auto', got {dtype!r}")
        self.model = cast_for_inference(model, dtype)
        self.compiled_kernels = fast_kernels and (compile if compiled_kernels is None else compiled_kernels)
        if fast_kernels:
            install_fast_kernels(self.model, compiled=self.compiled_kernels)
        self.dtype = dtype
        self.device = next(self.model.parameters()).device
        self.slow_bf16 = dtype == torch.bfloat16 and self.device.type == "cpu" and not cpu_has_native_bf16()
        if self.slow_bf16:
            warnings.warn(slow_bf16_warning("a bf16 FastModel", "dtype=torch.bfloat16", advice=(
                'use dtype="auto" (what --fast runs: fp32 on this CPU) or torch.float32')))
        self._forward_signature = inspect.signature(self.model.forward)
        self._prepare_signature = inspect.signature(self.model.prepare)
        self._cache_key: tuple | None = None
        self._cache: dict | None = None
        n = len(self.model.blocks)
        self.branches = self.model.active_branches() if self.is_acdit and skip_zero_gates else None
        b = self.branches or dict(fa=[True] * n, ta=[True] * n, inverse=True)
        self.use_fa, self.use_ta, self.use_inverse_cond = b["fa"], b["ta"], b["inverse"]
        self._core = self.model.core
        self.compiled = False
        if compile:
            self._try_compile()

    @property
    def cfg(self):
        return self.model.cfg

    @property
    def ac_cfg(self):
        """The wrapped copy's AC-DiT config (None for a CDiT); assigning it switches the copy's
        ablation flags (`drnwm.eval` does), which the next `prepare` reads."""
        return getattr(self.model, "ac_cfg", None)

    @ac_cfg.setter
    def ac_cfg(self, value) -> None:
        self.model.ac_cfg = value
        self.clear_cache()

    # -- compile with fallback -----------------------------------------------------------------
    def _try_compile(self) -> None:
        try:
            self._core = torch.compile(self.model.core, dynamic=False)
            self.compiled = True
        except Exception as e:  # torch.compile missing / unsupported platform
            warnings.warn(f"torch.compile unavailable ({e}); using eager")
            self._core = self.model.core

    def _run_core(self, h, c, prepared):
        if not self.compiled:
            return self.model.core(h, c, prepared)
        try:
            # Freezing (weights as constants: oneDNN pre-packing, bias fused into the matmul) is
            # read when a graph is compiled, i.e. inside a call; `options=` does not reach it.
            with torch._inductor.config.patch(freezing=True):
                return self._core(h, c, prepared)
        except Exception as e:
            warnings.warn(f"torch.compile failed ({type(e).__name__}: {e}); falling back to eager")
            self._core, self.compiled = self.model.core, False
            return self.model.core(h, c, prepared)

    # -- step-invariant preparation: the model's, cast ------------------------------------------
    @torch.no_grad()
    def prepare(self, *args, **kwargs) -> dict:
        """`model.prepare` on the cast copy (its arguments; AC-DiT: K= the chunk length), with the
        image-like inputs cast to the compute dtype, and its tokens and masks in the form the
        blocks take (masks additive in the compute dtype, `_prepare_mask`)."""
        bound = self._prepare_signature.bind(*args, **kwargs)
        for name in _COMPUTE_DTYPE_INPUTS:
            v = bound.arguments.get(name)
            if v is not None:
                bound.arguments[name] = v.to(self.dtype)
        if self.is_acdit:
            bound.arguments.setdefault("branches", self.branches)
        prepared = self.model.prepare(*bound.args, **bound.kwargs)
        for name in _PREPARED_TOKENS:
            if prepared.get(name) is not None:
                prepared[name] = prepared[name].to(self.dtype)
        for name in _PREPARED_MASKS:
            m = prepared.get(name)
            if m is not None:
                prepared[name] = self._prepare_mask(additive_mask(m, self.dtype) if m.dtype == torch.bool
                                                    else m.to(self.dtype))
        return prepared

    def _prepare_mask(self, mask: torch.Tensor) -> torch.Tensor | dict:
        """An additive (B, 1, Lq, Lk + 1) mask -> the form the installed attention takes."""
        return split_bias_mask(mask) if self.compiled_kernels else mask

    def _cached(self, key_tensors: tuple, build) -> dict:
        key = tuple(_signature(z) for z in key_tensors)
        if self._cache_key is not None and key == self._cache_key[0]:
            return self._cache
        self._cache, self._cache_key = build(), (key, key_tensors)  # hold the tensors (see _signature)
        return self._cache

    def clear_cache(self) -> None:
        self._cache = self._cache_key = None

    # -- one denoising step ----------------------------------------------------------------------
    @torch.no_grad()
    def step(self, x: torch.Tensor, t: torch.Tensor, prepared: dict) -> torch.Tensor:
        """`model.step` on the cast copy with x in the compute dtype and the (compiled) core; fp32 out."""
        return self.model.step(x.to(self.dtype), t, prepared, dtype=self.dtype, core=self._run_core).float()

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, t: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        """Same arguments and result as the model's forward (fp32 in / out), e.g. CDiT: x (B, C, H, W)
        -> (B, 2C, H, W); AC-DiT: x (B, K, C, H, W) -> (B, K, 2C, H, W)."""
        cond = self._forward_signature.bind(x, t, *args, **kwargs).arguments
        del cond["x"], cond["t"]
        extra = {"K": x.shape[1]} if self.is_acdit else {}
        key = (*cond.values(), *extra.values())
        prepared = self._cached(key, lambda: self.prepare(**cond, **extra))
        return self.step(x, t, prepared)
