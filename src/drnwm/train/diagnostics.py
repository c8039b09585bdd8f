"""Held-out probes of whether a CDiT uses its conditioning (logged during training, printed in the
run summary, and run on a checkpoint by `drnwm probe conditioning`, drnwm.probes.conditioning).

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

from drnwm.data.samples import collate_dicts
from drnwm.train.sampler import per_sample_randint, per_sample_randn

_SALT_PROBE = 777
LOW_T_RANGE = (0, 250)  # the low-noise timesteps the training runs' conditioning probe also scores
HELD_OUT_SEED = 12345  # the draw of the held-out probe samples (training's and `drnwm probe conditioning`'s)


class _HeldOutProbe:
    """Fixed held-out samples (evenly spaced over `samples`, keyed 0..n-1) collated once, and the
    per-sample t in t_range and noise both probes draw from those keys."""

    too_few = "the probe needs at least 2 held-out samples"

    def __init__(self, samples, n: int, diffusion, device="cpu", t_range=(500, 1000), seed: int = 0):
        if len(samples) < 2:
            raise ValueError(f"{self.too_few} (check data.diag_split)")
        n = min(int(n), len(samples))
        idx = np.linspace(0, len(samples) - 1, n).round().astype(int)
        items = []
        for k, i in enumerate(idx):
            it = samples[int(i)]
            it["sample_key"] = torch.tensor(int(k), dtype=torch.int64)
            items.append(it)
        self.batch = collate_dicts(items)
        self.diffusion, self.device = diffusion, torch.device(device)
        self.t_range, self.seed, self.n = t_range, seed, n

    def _batch(self) -> dict:
        return {k: (v.to(self.device) if isinstance(v, torch.Tensor) else v) for k, v in self.batch.items()}

    def _noised(self, keys: torch.Tensor, x0: torch.Tensor, t_range: tuple[int, int] | None = None):
        """(t, x_t) for the samples `keys`: t in t_range (default the probe's), the same noise at every call."""
        keys = keys.cpu()
        lo, hi = t_range or self.t_range
        t = (lo + per_sample_randint(keys, hi - lo, self.seed, _SALT_PROBE)).to(self.device)
        noise = per_sample_randn(keys, tuple(x0.shape[1:]), self.seed, _SALT_PROBE + 1).to(x0)
        return t, self.diffusion.q_sample(x0, t, noise)


class ConditioningProbe(_HeldOutProbe):
    """probe(model) -> {"x0_mse_true", "x0_mse_ctx_swap", "x0_mse_act_swap", "x0_mse_copy_last",
    "ctx_gap", "act_gap"} (gaps = swapped / true MSE), all on the same held-out samples and noise.

    With `low_t_range` (e.g. (0, 250)) also "x0_mse_true_low_t": the true-context x0-MSE at those
    low-noise timesteps, where the texture is made (t_range's high-noise steps decide the layout; a
    loss weighting such as Min-SNR moves the budget between the two, so one range alone can show no
    progress)."""

    too_few = "the conditioning probe needs at least 2 held-out samples"

    def __init__(self, samples, n: int, diffusion, to_latents, device="cpu", t_range=(500, 1000), seed: int = 0,
                 low_t_range: tuple[int, int] | None = None):
        super().__init__(samples, n, diffusion, device, t_range, seed)
        self.to_latents, self.low_t_range = to_latents, low_t_range

    @torch.no_grad()
    def __call__(self, model) -> dict[str, float]:
        return self.summary(self.per_sample(model))

    @staticmethod
    def summary(per: dict[str, torch.Tensor]) -> dict[str, float]:
        """The means and gaps of `per_sample`'s values (what calling the probe returns)."""
        out = {f"x0_mse_{k}": v.mean().item() for k, v in per.items()}
        out["ctx_gap"] = out["x0_mse_ctx_swap"] / max(out["x0_mse_true"], 1e-12)
        out["act_gap"] = out["x0_mse_act_swap"] / max(out["x0_mse_true"], 1e-12)
        return out

    @torch.no_grad()
    def per_sample(self, model) -> dict[str, torch.Tensor]:
        """{"true", "ctx_swap", "act_swap", "copy_last"}: each sample's x0-MSE, (n,) tensors in the
        probe's fixed sample order (so two models' values pair sample for sample)."""
        was_training = model.training
        model.eval()
        b = self._batch()
        ctx, tgt = self.to_latents(b)                       # (B, N, C, h, w), (B, G, C, h, w)
        x0, y, rel_t = tgt[:, 0].float(), b["actions"][:, 0], b["rel_t"][:, 0]
        noised = self._noised(b["sample_key"], x0)

        def mse(context, action, noised=noised):
            t, x_t = noised
            out = model(x_t, t, action, context, rel_t)
            pred = self.diffusion.predict_x0(out.float(), x_t, t)
            return ((pred - x0) ** 2).flatten(1).mean(1)

        roll = lambda z: torch.roll(z, 1, dims=0)  # noqa: E731  another sample's
        true, cs, acs = mse(ctx, y), mse(roll(ctx), y), mse(ctx, roll(y))
        copy = ((ctx[:, -1].float() - x0) ** 2).flatten(1).mean(1)
        out = {"true": true, "ctx_swap": cs, "act_swap": acs, "copy_last": copy}
        if self.low_t_range is not None:
            out["true_low_t"] = mse(ctx, y, self._noised(b["sample_key"], x0, self.low_t_range))
        if was_training:
            model.train()
        return out


class AnchorProbe(_HeldOutProbe):
    """probe(acdit) -> does the AC-DiT use its future anchor (issue 14)?

    On fixed held-out chunk samples, at t in [500, 1000) with the same noise: the x0-MSE over the
    chunk with the true anchor ("anchor"), another sample's anchor ("anchor_swap") and none
    ("no_anchor"); the model-free references copy-last and the linear blend from the last context
    frame to the anchor; anchor_gap = anchor_swap / anchor. Also the mean |gate| of FA and TA over
    the blocks, gamma_cond, and FA's attention entropy as a fraction of uniform (1.0 = FA attends
    to every anchor token alike, i.e. carries no spatial information)."""

    too_few = "the anchor probe needs at least 2 held-out chunk samples"

    def __init__(self, samples, n: int, diffusion, chunk_inputs, device="cpu", t_range=(500, 1000), seed: int = 0):
        super().__init__(samples, n, diffusion, device, t_range, seed)
        self.chunk_inputs = chunk_inputs

    @torch.no_grad()
    def __call__(self, model) -> dict[str, float]:
        was_training = model.training
        model.eval()
        b = self._batch()
        keys, ctx, x0, kw = self.chunk_inputs(b)          # x0 (B, K, C, h, w)
        x0 = x0.float()
        t, x_t = self._noised(keys, x0)

        def mse(**extra):
            out = model(x_t, t, b["actions"], b["rel_t"], ctx, **extra)
            return ((self.diffusion.predict_x0(out.float(), x_t, t) - x0) ** 2).flatten(1).mean(1)

        entropies, hooks = [], []

        def fa_hook(mod, args, kwargs_):
            mask = args[2] if len(args) > 2 else kwargs_.get("attn_mask")
            p = mod.attention_probs(args[0], args[1], mask)                  # (B, H, Lq, Lk)
            ent = -(p * p.clamp_min(1e-12).log()).sum(-1) / np.log(p.shape[-1])
            entropies.append(ent.mean().item())

        for blk in getattr(model, "blocks", []):
            if hasattr(blk, "fttn"):
                hooks.append(blk.fttn.register_forward_pre_hook(fa_hook, with_kwargs=True))
        try:
            true = mse(**kw)
        finally:
            for h in hooks:
                h.remove()
        swapped = dict(kw, future=torch.roll(kw["future"], 1, 0))
        swap = mse(**swapped)
        none = mse(**{k: v for k, v in kw.items() if k not in ("future", "actions_inv", "rel_t_future", "mask_future")})
        last = ctx[:, -1:].float().expand_as(x0)
        K = x0.shape[1]
        w = (torch.arange(1, K + 1, dtype=x0.dtype, device=x0.device) / (K + 1)).view(1, K, 1, 1, 1)
        blend = ((1 - w) * last + w * kw["future"].float()[:, None] - x0) ** 2
        if was_training:
            model.train()
        blocks = [blk for blk in getattr(model, "blocks", []) if hasattr(blk, "gate_fut")]
        out = {"x0_mse_anchor": true.mean().item(), "x0_mse_anchor_swap": swap.mean().item(),
               "x0_mse_no_anchor": none.mean().item(), "x0_mse_blend": blend.flatten(1).mean().item(),
               "x0_mse_copy_last": ((last - x0) ** 2).flatten(1).mean().item(),
               "gate_fut": float(np.mean([blk.gate_fut.abs().mean().item() for blk in blocks])) if blocks else 0.0,
               "gate_chunk": float(np.mean([blk.gate_chunk.abs().mean().item() for blk in blocks])) if blocks else 0.0,
               "gamma_cond": float(getattr(model, "gamma_cond", torch.zeros(())).item()),
               "fa_entropy": float(np.mean(entropies)) if entropies else float("nan")}
        out["anchor_gap"] = out["x0_mse_anchor_swap"] / max(out["x0_mse_anchor"], 1e-12)
        return out


def describe(diag: dict, raw: dict | None = None, probe=None) -> str:
    """One line for a probe's result (EMA), of either probe: the run summary's (``raw`` None) or,
    with the raw weights' result, the run log's at each diagnostics step. ``probe``: the probe that
    made ``diag``, whose timestep ranges the line names (default: the probes' defaults)."""
    lo, hi = getattr(probe, "t_range", (500, 1000))
    low = getattr(probe, "low_t_range", None) or LOW_T_RANGE
    if "anchor_gap" in diag:
        line = (f"held-out chunk x0-MSE at t in [{lo}, {hi}): true anchor {diag['x0_mse_anchor']:.4f}, swapped anchor "
                f"{diag['x0_mse_anchor_swap']:.4f} ({diag['anchor_gap']:.3f}x), no anchor {diag['x0_mse_no_anchor']:.4f}, "
                f"linear blend {diag['x0_mse_blend']:.4f}, copy-last {diag['x0_mse_copy_last']:.4f}")
        if raw is None:
            return line
        return (f"{line}; |gate_fut| {diag['gate_fut']:.2e}, FA entropy {diag['fa_entropy']:.3f} of uniform "
                f"(EMA; raw weights: {raw['anchor_gap']:.3f}x, |gate_fut| {raw['gate_fut']:.2e})")
    line = (f"held-out x0-MSE at t in [{lo}, {hi}): true context {diag['x0_mse_true']:.4f}, swapped context "
            f"{diag['x0_mse_ctx_swap']:.4f} ({diag['ctx_gap']:.2f}x), swapped action {diag['x0_mse_act_swap']:.4f} "
            f"({diag['act_gap']:.2f}x), copy-last {diag['x0_mse_copy_last']:.4f}")
    if "x0_mse_true_low_t" in diag:
        line += f"; at t in [{low[0]}, {low[1]}): true context {diag['x0_mse_true_low_t']:.4f}"
    if raw is None:
        return line
    return f"{line} (EMA; raw weights: gaps {raw['ctx_gap']:.2f}x / {raw['act_gap']:.2f}x)"
