"""What the CPU can do that changes which code path is fast."""

from __future__ import annotations

import torch


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has bf16 matrix instructions oneDNN uses (AVX512-BF16 / AMX). Without them
    bf16 matmuls are emulated: on an AVX2-only AMD EPYC, a (3072 x 192) @ (192 x 576) linear took
    156 ms in bf16 against 14 ms in fp32 (1 thread), and the fast path ran the shipped
    synthetic-ae-cdit 5-6x slower than fp32 (docs/inference.md)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


SLOW_BF16_WARNING = ("this CPU has no bf16 matrix instructions (no AVX512-BF16 / AMX): bf16 is emulated and the "
                     "fast path is several times SLOWER than fp32 here; leave --fast off on this machine")
