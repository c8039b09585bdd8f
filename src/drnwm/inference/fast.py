"""The fast inference path for CDiT / AC-DiT: bf16 weights and activations, step-invariant work
done once per sample, prepared attention masks, optional torch.compile.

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
import logging
import warnings

import torch
import torch.nn as nn

from drnwm.inference.kernels import install_fast_kernels, split_bias_mask
from drnwm.masks.attention import cross_attention_mask, ensure_nonempty_rows

log = logging.getLogger(__name__)

# Small per-sample MLPs on sinusoidal features: kept in fp32 (cheap, and bf16 would alias the
# features of large timesteps / small action differences).
FP32_MODULES = ("t_embedder", "time_embedder", "y_embedder", "inv_y_embedder", "future_time_embedder")
FP32_PARAMS = ("gamma_cond",)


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
    if z is None:
        return None
    return (z.data_ptr(), tuple(z.shape), z.stride(), z.dtype, z.device, z._version)


class FastModel:
    """Inference wrapper of a CDiT or AC-DiT (see the module docstring).

    Args:
        model: a CDiT or ACDiT (fp32). It is copied; the copy is cast and frozen.
        dtype: compute dtype (torch.bfloat16 for the fast path, torch.float32 for exact reuse).
        compile: run the blocks through torch.compile (inductor, with weight freezing: constant
            weights let inductor pre-pack them for oneDNN matmuls with the bias fused in);
            falls back to eager with a warning when compilation fails or is unavailable.
        skip_zero_gates: skip AC-DiT branches whose gate is exactly zero (exact: they add 0).
        fast_kernels: use `drnwm.inference.kernels` (TA without SDPA; when compiled also the bias key
            folded in by log-sum-exp and the exp-form GELU); False keeps the model's own code.
        compiled_kernels: force the compile-only kernels on or off (default: on when compiling,
            where their elementwise work fuses; in eager the separate passes cost more than they save).
    """

    def __init__(self, model: nn.Module, dtype: torch.dtype = torch.bfloat16, compile: bool = False,
                 skip_zero_gates: bool = True, fast_kernels: bool = True, compiled_kernels: bool | None = None):
        self.is_acdit = hasattr(model, "ac_cfg")
        self.model = cast_for_inference(model, dtype)
        self.compiled_kernels = fast_kernels and (compile if compiled_kernels is None else compiled_kernels)
        if fast_kernels:
            install_fast_kernels(self.model, compiled=self.compiled_kernels)
        self.cfg = model.cfg
        self.ac_cfg = getattr(model, "ac_cfg", None)
        self.dtype = dtype
        self.device = next(self.model.parameters()).device
        self._cache_key: tuple | None = None
        self._cache: dict | None = None
        m = self.model
        if self.is_acdit and skip_zero_gates:
            self.use_fa = [bool(b.gate_fut.ne(0).any()) for b in m.blocks]
            self.use_ta = [bool(b.gate_chunk.ne(0).any()) for b in m.blocks]
            self.use_inverse_cond = bool(m.gamma_cond.ne(0))
        else:
            n = len(m.blocks)
            self.use_fa, self.use_ta, self.use_inverse_cond = [True] * n, [True] * n, True
        self._core = self._core_eager
        self.compiled = False
        if compile:
            self._try_compile()

    # -- compile with fallback -----------------------------------------------------------------
    def _try_compile(self) -> None:
        try:
            self._core = torch.compile(self._core_eager, dynamic=False)
            self.compiled = True
        except Exception as e:  # torch.compile missing / unsupported platform
            warnings.warn(f"torch.compile unavailable ({e}); using eager")
            self._core = self._core_eager

    def _run_core(self, *args):
        if not self.compiled:
            return self._core_eager(*args)
        try:
            # Freezing (weights as constants: oneDNN pre-packing, bias fused into the matmul) is
            # read when a graph is compiled, i.e. inside a call; `options=` does not reach it.
            with torch._inductor.config.patch(freezing=True):
                return self._core(*args)
        except Exception as e:
            warnings.warn(f"torch.compile failed ({type(e).__name__}: {e}); falling back to eager")
            self._core, self.compiled = self._core_eager, False
            return self._core_eager(*args)

    def _core_eager(self, h, c, ctx, cross_mask, fut, fut_mask, K: int):
        """Blocks + final layer. h (B*K, L, D), c (B*K, D) in the compute dtype -> (B*K, 2C, H, W)."""
        m = self.model
        if self.is_acdit:
            chunk = self.ac_cfg.use_chunk_attn
            for i, block in enumerate(m.blocks):
                h = block(h, c, ctx, cross_mask, fut if self.use_fa[i] else None, fut_mask, K,
                          chunk and self.use_ta[i])
        else:
            for block in m.blocks:
                h = block(h, c, ctx, cross_mask)
        return m.unpatchify(m.final_layer(h, c))

    # -- step-invariant preparation ------------------------------------------------------------
    def prepare_cdit(self, y, x_cond, rel_t, context_tokens=None, cross_mask=None) -> dict:
        m, dt = self.model, self.dtype
        with torch.no_grad():
            if context_tokens is None:
                context_tokens = m.embed_context(x_cond.to(dt))
            cat = m.embed_concat(None if x_cond is None else x_cond.to(dt))
            return dict(ctx=context_tokens.to(dt), time=m.time_embedder(rel_t.float()), concat=cat,
                        act=None if y is None else m.y_embedder(y.float()),
                        cross_mask=None if cross_mask is None else self._prepare_mask(
                            additive_mask(cross_mask, dt) if cross_mask.dtype == torch.bool else cross_mask.to(dt)))

    def prepare_acdit(self, K, actions, rel_t, context, future=None, actions_inv=None, rel_t_future=None,
                      mask_past=None, mask_future=None, context_tokens=None, future_tokens=None) -> dict:
        m, dt, cfg = self.model, self.dtype, self.ac_cfg
        use_future = cfg.use_future and (future is not None or future_tokens is not None)
        if K > cfg.chunk_size and cfg.use_chunk_attn:
            raise ValueError(f"chunk of {K} frames exceeds chunk_size {cfg.chunk_size}")
        rep = lambda z: z.repeat_interleave(K, dim=0)  # noqa: E731
        with torch.no_grad():
            if context_tokens is None:
                context_tokens = m.embed_context(context.to(dt))
            cat = m.embed_concat(None if context is None else context.to(dt))
            out = dict(ctx=rep(context_tokens.to(dt)), time=m.time_embedder(rel_t.flatten(0, 1).float()),
                       concat=None if cat is None else rep(cat),
                       act=None if actions is None else m.y_embedder(actions.flatten(0, 1).float()),
                       inverse=None, fut=None, fut_mask=None, cross_mask=None, use_future=use_future)
            if use_future:
                if actions_inv is None or rel_t_future is None:
                    raise ValueError("a future anchor needs actions_inv (B, K, 3) and rel_t_future (B, K)")
                if self.use_inverse_cond:
                    out["inverse"] = m.gamma_cond * (m.inv_y_embedder(actions_inv.flatten(0, 1).float())
                                                     + m.future_time_embedder(rel_t_future.flatten(0, 1).float()))
                fut = future_tokens if future_tokens is not None else m.embed_future(future.to(dt))
                out["fut"] = rep(fut.to(dt))
            if cfg.use_mask and mask_past is not None:
                out["cross_mask"] = self._prepare_mask(additive_mask(cross_attention_mask(
                    mask_past.flatten(0, 1), n_context=self.cfg.context_size, geometry_frame=-1, n_extra_keys=1), dt))
            if cfg.use_mask and use_future and mask_future is not None:
                out["fut_mask"] = self._prepare_mask(additive_mask(cross_attention_mask(
                    mask_future.flatten(0, 1), n_context=1, geometry_frame=0, n_extra_keys=1), dt))
        return out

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
    def __call__(self, x: torch.Tensor, t: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        return self.forward_acdit(x, t, *args, **kwargs) if self.is_acdit else self.forward_cdit(x, t, *args, **kwargs)

    @torch.no_grad()
    def forward_cdit(self, x, t, y, x_cond, rel_t, context_tokens=None, cross_mask=None) -> torch.Tensor:
        """Same arguments and result as CDiT.forward; x (B, C, H, W) -> (B, 2C, H, W) fp32."""
        st = self._cached((y, x_cond, rel_t, context_tokens, cross_mask),
                          lambda: self.prepare_cdit(y, x_cond, rel_t, context_tokens, cross_mask))
        return self.step_cdit(x, t, st)

    def step_cdit(self, x, t, st: dict) -> torch.Tensor:
        m = self.model
        c = m.t_embedder(t) + st["time"]        # same summation order as CDiT.condition
        if st["act"] is not None:
            c = c + st["act"]
        h = m.embed_target(x.to(self.dtype), st["concat"])
        return self._run_core(h, c.to(self.dtype), st["ctx"], st["cross_mask"], None, None, 1).float()

    @torch.no_grad()
    def forward_acdit(self, x, t, actions, rel_t, context, future=None, actions_inv=None, rel_t_future=None,
                      mask_past=None, mask_future=None, context_tokens=None, future_tokens=None) -> torch.Tensor:
        """Same arguments and result as ACDiT.forward; x (B, K, C, H, W) -> (B, K, 2C, H, W) fp32."""
        K = x.shape[1]
        key = (actions, rel_t, context, future, actions_inv, rel_t_future, mask_past, mask_future,
               context_tokens, future_tokens, torch.tensor(K))
        st = self._cached(key[:-1], lambda: self.prepare_acdit(
            K, actions, rel_t, context, future, actions_inv, rel_t_future, mask_past, mask_future,
            context_tokens, future_tokens))
        if st["ctx"].shape[0] != x.shape[0] * K:  # same tensors, other chunk size: rebuild
            self.clear_cache()
            return self.forward_acdit(x, t, actions, rel_t, context, future, actions_inv, rel_t_future,
                                      mask_past, mask_future, context_tokens, future_tokens)
        return self.step_acdit(x, t, st)

    def step_acdit(self, x, t, st: dict) -> torch.Tensor:
        m = self.model
        B, K = x.shape[:2]
        c = m.t_embedder(t.repeat_interleave(K, dim=0)) + st["time"]  # ACDiT.condition's order
        if st["act"] is not None:
            c = c + st["act"]
        if st["use_future"] and self.use_inverse_cond:
            c = c + st["inverse"]
        h = m.embed_target(x.flatten(0, 1).to(self.dtype), st["concat"])
        out = self._run_core(h, c.to(self.dtype), st["ctx"], st["cross_mask"], st["fut"], st["fut_mask"], K)
        return out.float().unflatten(0, (B, K))
