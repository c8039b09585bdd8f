"""Does a trained AC-DiT use its future anchor? Held-out MSE on test-split chunk samples.

    .venv/bin/python lab/anchor_use.py --data DIR --acdit CKPT_DIR --cdit CKPT_DIR [--cdit CKPT_DIR ...]

Every model sees the same x_t, t and noise: the AC-DiT with its anchor + masks, with another
sample's anchor, without the anchor (future=None), and each CDiT predicting every goal one-shot from
the context; plus two model-free references, copying the last context frame and the linear blend
from it to the anchor. Reported: x0-MSE at t in [500, 1000) per chunk position, and paired
differences against the anchored AC-DiT with 95% bootstrap CIs over the chunks. Equal numbers with
the true, swapped and no anchor mean the anchor branch is not used (yet). With --cross-attention
two more rows say how much the epipolar masks could change: the AC-DiT with its masks all open
(full attention), and with its past cross-attention (PA, the branch M_past restricts) switched off in
every block (its output zeroed by a forward hook); a model whose x0 barely moves without PA cannot
be steered by masks on PA. It also prints, for a model trained with masks, how much attention PA
and FA put (without the mask, at the same inputs) on the keys the masks forbid: what the masks
can take away. The x0 estimate follows
the checkpoint's prediction target (eps or x0), and the samples are built with the model's
rel_t_scale (the input contract, drnwm.data.actions.model_inputs).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math

import torch

from drnwm.data.gnm import GNMDataset
from drnwm.data.samples import ChunkSamples, collate_dicts
from drnwm.diffusion import GaussianDiffusion
from drnwm.masks.epipolar import MaskConfig
from drnwm.models import from_pretrained
from drnwm.rollout.model import checkpoint_mask_config, checkpoint_tokenizer
from drnwm.masks.samples import MaskedChunks


@contextlib.contextmanager
def past_cross_attention_off(model):
    """Every block's PA output (`cttn`, CDiT's context cross-attention) zeroed while inside."""
    hooks = [b.cttn.register_forward_hook(lambda _m, _i, out: torch.zeros_like(out)) for b in model.blocks]
    try:
        yield
    finally:
        for h in hooks:
            h.remove()


@contextlib.contextmanager
def forbidden_attention_mass(model, store: dict):
    """While inside, for every masked call of PA (`cttn`) and FA (`fttn`): the attention the module
    would give without its mask, at the same inputs, summed over the keys the mask forbids, and over
    the geometry frame's block (PA: the last context frame; FA: the anchor), both averaged over
    queries and heads, and its entropy (of uniform over all keys) -> store["PA" | "FA"] =
    [(forbidden, geometry block, entropy), ...]. Masks can only move what attention puts on the
    keys they forbid."""
    def hook(name):
        def record(mod, args, kwargs):
            mask = args[2] if len(args) > 2 else kwargs.get("attn_mask")
            if mask is None or mask.dtype != torch.bool:
                return
            p = mod.attention_probs(args[0], args[1], None)          # (B, H, Lq, Lk)
            L, end = p.shape[-2], p.shape[-1] - mod.n_extra_keys
            entropy = -(p * p.clamp_min(1e-12).log()).sum(-1) / math.log(p.shape[-1])
            store.setdefault(name, []).append(((p * (~mask)[:, None]).sum(-1).mean().item(),
                                               p[..., end - L:end].sum(-1).mean().item(), entropy.mean().item()))
        return record
    hooks = [h for b in model.blocks for h in (b.cttn.register_forward_pre_hook(hook("PA"), with_kwargs=True),
                                               b.fttn.register_forward_pre_hook(hook("FA"), with_kwargs=True))]
    try:
        yield
    finally:
        for h in hooks:
            h.remove()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--acdit", required=True)
    ap.add_argument("--cdit", action="append", default=[])
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t-range", type=int, nargs=2, default=(500, 1000), metavar=("LO", "HI"),
                    help="diffusion steps drawn in [LO, HI) (default: the high-noise half, where the layout is decided)")
    ap.add_argument("--cross-attention", action="store_true",
                    help="also: masks all open, and the past cross-attention (PA) switched off")
    args = ap.parse_args()

    acdit, acfg = from_pretrained(args.acdit)
    acdit = acdit.float().eval().requires_grad_(False)
    size = acfg.get("dataset", {}).get("image_size", 64)
    ds = GNMDataset(args.data, image_size=size)
    grid = acdit.cfg.input_size // acdit.cfg.patch_size  # acdit.cfg: the CDiT config; ac_cfg: AC-DiT's
    # the masks as the checkpoint was trained with them (matcher, upscale, thresholds), like inference
    notes: list = []
    mask_config = dataclasses.replace(checkpoint_mask_config(acfg.get("masks"), notes) or MaskConfig(),
                                      image_size=(size, size), grid=(grid, grid))
    print(f"masks: {mask_config.matcher} x{mask_config.match_upscale:g}, n_min {mask_config.n_min}, "
          f"n_sat {mask_config.n_sat}" + (f" ({'; '.join(notes)})" if notes else "")
          + ("" if acdit.ac_cfg.use_mask else " (the model was trained without masks: it ignores them)"))
    chunks = MaskedChunks(ChunkSamples(ds, split="test", chunk_size=acdit.ac_cfg.chunk_size, seed=123,
                                       rel_t_scale=acdit.cfg.rel_t_scale),
                          mask_config, "poses")
    tok = checkpoint_tokenizer(args.acdit, acfg)  # an export's own tokenizer/ resolved as rollouts do
    cdits = {path: from_pretrained(path)[0].float().eval() for path in args.cdit}
    for path, m in cdits.items():
        if m.cfg.rel_t_scale != acdit.cfg.rel_t_scale or m.cfg.action_scale != acdit.cfg.action_scale:
            raise SystemExit(f"{path}: its rel_t / action scales differ from the AC-DiT's; compare models of one recipe")
    diffusion = GaussianDiffusion(prediction=(acfg.get("diffusion") or {}).get("prediction", "eps"))
    g = torch.Generator().manual_seed(args.seed)
    idx = torch.randperm(len(chunks), generator=g)[: args.samples].tolist()
    print("gamma_cond", round(float(acdit.gamma_cond), 5),
          "mean |gate_fut| per block", [round(float(b.gate_fut.abs().mean()), 5) for b in acdit.blocks],
          "mean |gate_chunk| per block", [round(float(b.gate_chunk.abs().mean()), 5) for b in acdit.blocks])
    lo, hi = args.t_range
    extra = ["acdit (masks all open)", "acdit (past cross-attention off)"] if args.cross_attention else []
    names = ["acdit (anchor + masks)", "acdit (swapped anchor)", "acdit (no future anchor)", *extra, *cdits,
             "copy last context frame", "linear blend last frame -> anchor"]
    res: dict[str, list] = {n: [] for n in names}
    mass: dict[str, list] = {}
    enc = lambda x: tok.encode(x.flatten(0, 1)).unflatten(0, x.shape[:2])  # noqa: E731
    with torch.no_grad():
        for s in range(0, len(idx), 8):
            b = collate_dicts([chunks[i] for i in idx[s:s + 8]])
            B = len(b["traj"])
            ctx, x0, fut = enc(b["context"]), enc(b["targets"]), tok.encode(b["future"])
            K = x0.shape[1]
            t = torch.randint(lo, hi, (B,), generator=g)
            noise = torch.randn(x0.shape, generator=g)
            x_t = diffusion.q_sample(x0, t, noise)

            def err(out, xt=x_t, tt=t):  # per sample and chunk position: MSE of the x0 estimate (B, K)
                return ((diffusion.predict_x0(out.float(), xt, tt) - x0) ** 2).flatten(2).mean(2)

            def ac(future, **kw):
                return acdit(x_t, t, b["actions"], b["rel_t"], ctx, future=future, **kw)

            full = dict(actions_inv=b["actions_inv"], rel_t_future=b["rel_t_future"],
                        mask_past=b["mask_past"], mask_future=b["mask_future"])
            with forbidden_attention_mass(acdit, mass) if args.cross_attention else contextlib.nullcontext():
                res["acdit (anchor + masks)"].append(err(ac(fut, **full)))
            res["acdit (swapped anchor)"].append(err(ac(torch.roll(fut, 1, 0), **full)))  # another sample's
            res["acdit (no future anchor)"].append(err(ac(None)))
            if args.cross_attention:
                res["acdit (masks all open)"].append(err(ac(fut, **dict(full, mask_past=None, mask_future=None))))
                with past_cross_attention_off(acdit):
                    res["acdit (past cross-attention off)"].append(err(ac(fut, **full)))
            for path, m in cdits.items():
                flat_t = t.repeat_interleave(K)
                out = m(x_t.flatten(0, 1), flat_t, b["actions"].flatten(0, 1), ctx.repeat_interleave(K, 0),
                        b["rel_t"].flatten(0, 1))
                x0_hat = diffusion.predict_x0(out.float(), x_t.flatten(0, 1), flat_t).unflatten(0, (B, K))
                res[path].append(((x0_hat - x0) ** 2).flatten(2).mean(2))
            last = ctx[:, -1:].expand_as(x0)
            w = (torch.arange(1, K + 1, dtype=x0.dtype) / (K + 1)).view(1, K, 1, 1, 1)
            res["copy last context frame"].append(((last - x0) ** 2).flatten(2).mean(2))
            res["linear blend last frame -> anchor"].append((((1 - w) * last + w * fut[:, None] - x0) ** 2).flatten(2).mean(2))
    res = {name: torch.cat(v) for name, v in res.items()}  # (n, K)
    for name, v in mass.items():
        forbidden, block, entropy = (sum(x) / len(v) for x in zip(*v))
        print(f"{name}: attention on the keys its mask forbids {forbidden:.2%} (without the mask, same inputs; "
              f"on the geometry frame's block {block:.2%}; entropy {entropy:.2f} of uniform; {len(v)} masked calls)")
    print(f"x0-MSE at t in [{lo}, {hi}) on {len(idx)} held-out chunks, per chunk position 1..K and overall:")
    for name, v in res.items():
        per = " ".join(f"{x:.4f}" for x in v.mean(0).tolist())
        print(f"{name:60s} {v.mean():.4f}  (positions: {per})")
    from drnwm.metrics.stats import paired_difference, relative_reduction_ci

    ref = res["acdit (anchor + masks)"].numpy()
    for other in ("acdit (no future anchor)", "acdit (swapped anchor)", *extra, "linear blend last frame -> anchor",
                  *cdits):
        a, b = res[other].numpy().mean(1), ref.mean(1)
        pd = paired_difference(a, b, lower_is_better=True)
        # the share of the other's error that the anchored AC-DiT removes (the issue's "beats by at least 5 %")
        rel, lo, hi = relative_reduction_ci(a, b)
        print(f"paired: {other} minus anchor: {pd['diff']:+.4f} [{pd['ci_low']:+.4f}, {pd['ci_high']:+.4f}] "
              f"({rel:+.1%} [{lo:+.1%}, {hi:+.1%}] of its error; anchor better in "
              f"{1 - pd['win_rate']:.0%} of chunks)")
    return res


if __name__ == "__main__":
    main()
