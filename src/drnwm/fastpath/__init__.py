"""The fast path for CDiT / AC-DiT sampling: step-invariant caching, fast kernels, torch.compile,
bf16 where the hardware computes it natively (fp32 elsewhere), batched memory-aware sampling.
Inference proper (world models, rollouts) is `drnwm.rollout`."""

from drnwm.fastpath.batching import FastSampler, activation_bytes_per_sample, available_memory_bytes, plan_batches
from drnwm.fastpath.fast import FastModel, additive_mask, cast_for_inference, fastest_dtype
from drnwm.fastpath.flops import step_flops

__all__ = ["FastModel", "FastSampler", "activation_bytes_per_sample", "additive_mask", "available_memory_bytes",
           "cast_for_inference", "fastest_dtype", "plan_batches", "step_flops"]
