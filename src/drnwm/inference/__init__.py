"""Kept for old imports: the bf16 / torch.compile fast path lives in `drnwm.fastpath` (inference
proper is `drnwm.rollout`). `drnwm.inference.<submodule>` names the same module objects."""

import sys

from drnwm.fastpath import *  # noqa: F401,F403
from drnwm.fastpath import __all__, batching, fast, flops, kernels  # noqa: F401

# `import drnwm.inference.fast` / `from drnwm.inference.kernels import ...` find these, not second copies.
for _module in (batching, fast, flops, kernels):
    sys.modules[f"{__name__}.{_module.__name__.rsplit('.', 1)[1]}"] = _module
