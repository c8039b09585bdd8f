"""What the CPU can do that changes which code path is fast."""

from __future__ import annotations

import torch


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has bf16 matrix instructions oneDNN uses (AVX512-BF16 / AMX). Without them
    bf16 matmuls are emulated and several times slower than fp32 (`python benchmarks/run.py bf16`;
    figures in docs/inference.md)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def slow_bf16_warning(what: str, switch: str, advice: str | None = None) -> str:
    """The warning for `what` (e.g. "a bf16 FastModel") run in bf16 on a CPU without bf16
    instructions; `switch` names the option to leave off, or `advice` says what to do instead."""
    return (f"this CPU has no bf16 matrix instructions (no AVX512-BF16 / AMX): bf16 is emulated and {what} is "
            f"several times SLOWER than fp32 here; " + (advice or f"leave {switch} off on this machine"))
