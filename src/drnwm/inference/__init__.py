"""Fast inference for CDiT / AC-DiT: bf16, step-invariant caching, batched memory-aware sampling."""

from drnwm.inference.batching import FastSampler, activation_bytes_per_sample, available_memory_bytes, plan_batches
from drnwm.inference.fast import FastModel, additive_mask, cast_for_inference
from drnwm.inference.flops import step_flops

__all__ = ["FastModel", "FastSampler", "activation_bytes_per_sample", "additive_mask", "available_memory_bytes",
           "cast_for_inference", "plan_batches", "step_flops"]
