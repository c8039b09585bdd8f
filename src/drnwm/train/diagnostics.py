"""Held-out probes of whether a CDiT uses its conditioning (logged during training, printed in the
run summary, and used by `scripts/conditioning_probe.py`).

On a fixed set of held-out one-shot samples (first goal of each), at diffusion steps t drawn in
[500, 1000) (the high-noise steps that decide the layout), the x0 estimate's MSE against the true
target with:
- the true context and action ("true"),
- another sample's context (the batch rolled by one: "ctx_swap"),
- another sample's action, own offset ("act_swap"),
and, for reference, copying the last context frame ("copy_last", no model). A model that uses its
context has ctx_swap / true well above 1 (issue 13 asks >= 1.2 for the shipped model, >= 1.2x
already at ~1,500 steps as the go / no-go point); a model that ignores it has 1.00.
"""

from __future__ import annotations

import numpy as np
import torch

from drnwm.train.sampler import per_sample_randint, per_sample_randn

_SALT_PROBE = 777


class ConditioningProbe:
    """probe(model) -> {"x0_mse_true", "x0_mse_ctx_swap", "x0_mse_act_swap", "x0_mse_copy_last",
    "ctx_gap", "act_gap"} (gaps = swapped / true MSE), all on the same held-out samples and noise."""

    def __init__(self, samples, n: int, diffusion, to_latents, device="cpu", t_range=(500, 1000), seed: int = 0):
        if len(samples) < 2:
            raise ValueError("the conditioning probe needs at least 2 held-out samples (check data.diag_split)")
        n = min(int(n), len(samples))
        idx = np.linspace(0, len(samples) - 1, n).round().astype(int)
        items = []
        for k, i in enumerate(idx):
            it = samples[int(i)]
            it["sample_key"] = torch.tensor(int(k), dtype=torch.int64)
            items.append(it)
        from drnwm.train.recipes import collate_dicts

        self.batch = collate_dicts(items)
        self.diffusion, self.to_latents, self.device = diffusion, to_latents, torch.device(device)
        self.t_range, self.seed, self.n = t_range, seed, n

    @torch.no_grad()
    def __call__(self, model) -> dict[str, float]:
        was_training = model.training
        model.eval()
        b = {k: (v.to(self.device) if isinstance(v, torch.Tensor) else v) for k, v in self.batch.items()}
        ctx, tgt = self.to_latents(b)                       # (B, N, C, h, w), (B, G, C, h, w)
        x0, y, rel_t = tgt[:, 0].float(), b["actions"][:, 0], b["rel_t"][:, 0]
        keys = b["sample_key"].cpu()
        lo, hi = self.t_range
        t = (lo + per_sample_randint(keys, hi - lo, self.seed, _SALT_PROBE)).to(self.device)
        noise = per_sample_randn(keys, tuple(x0.shape[1:]), self.seed, _SALT_PROBE + 1).to(x0)
        x_t = self.diffusion.q_sample(x0, t, noise)

        def mse(context, action):
            out = model(x_t, t, action, context, rel_t)
            pred = self.diffusion.predict_x0(out.float(), x_t, t)
            return ((pred - x0) ** 2).flatten(1).mean(1)

        roll = lambda z: torch.roll(z, 1, dims=0)  # noqa: E731  another sample's
        true, cs, acs = mse(ctx, y), mse(roll(ctx), y), mse(ctx, roll(y))
        copy = ((ctx[:, -1].float() - x0) ** 2).flatten(1).mean(1)
        if was_training:
            model.train()
        out = {"x0_mse_true": true.mean().item(), "x0_mse_ctx_swap": cs.mean().item(),
               "x0_mse_act_swap": acs.mean().item(), "x0_mse_copy_last": copy.mean().item()}
        out["ctx_gap"] = out["x0_mse_ctx_swap"] / max(out["x0_mse_true"], 1e-12)
        out["act_gap"] = out["x0_mse_act_swap"] / max(out["x0_mse_true"], 1e-12)
        return out
