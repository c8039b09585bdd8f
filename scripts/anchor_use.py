"""Does a trained AC-DiT use its future anchor? Held-out MSE on test-split chunk samples.

    .venv/bin/python scripts/anchor_use.py --data DIR --acdit CKPT_DIR --cdit CKPT_DIR [--cdit CKPT_DIR ...]

Every model sees the same x_t, t and noise: the AC-DiT with anchor + masks, the same AC-DiT without
the anchor (future=None), and each CDiT predicting every goal one-shot from the context. Equal
numbers for the first two mean the anchor branch is not used (yet). The MSE is of what the models
predict (eps for NWM-style models, x0 for x0-prediction ones, from the checkpoint's config), and the
samples are built with the model's rel_t_scale (the input contract, drnwm.data.actions.model_inputs).
"""

from __future__ import annotations

import argparse

import torch

from drnwm.data.gnm import GNMDataset
from drnwm.data.samples import ChunkSamples
from drnwm.diffusion import GaussianDiffusion
from drnwm.masks.epipolar import MaskConfig
from drnwm.models import from_pretrained
from drnwm.tokenizers import build_tokenizer
from drnwm.train.recipes import MaskedChunks, collate_dicts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--acdit", required=True)
    ap.add_argument("--cdit", action="append", default=[])
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    acdit, acfg = from_pretrained(args.acdit)
    acdit = acdit.float().eval().requires_grad_(False)
    size = acfg.get("dataset", {}).get("image_size", 64)
    ds = GNMDataset(args.data, image_size=size)
    grid = acdit.cfg.input_size // acdit.cfg.patch_size  # acdit.cfg: the CDiT config; ac_cfg: AC-DiT's
    chunks = MaskedChunks(ChunkSamples(ds, split="test", chunk_size=acdit.ac_cfg.chunk_size, seed=123,
                                       rel_t_scale=acdit.cfg.rel_t_scale),
                          MaskConfig(image_size=(size, size), grid=(grid, grid)), "poses")
    tok = build_tokenizer(acfg["tokenizer"])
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
    res: dict[str, list] = {"acdit (anchor + masks)": [], "acdit (no future anchor)": [], **{p: [] for p in cdits}}
    enc = lambda x: tok.encode(x.flatten(0, 1)).unflatten(0, x.shape[:2])  # noqa: E731
    with torch.no_grad():
        for s in range(0, len(idx), 8):
            b = collate_dicts([chunks[i] for i in idx[s:s + 8]])
            B = len(b["traj"])
            ctx, x0, fut = enc(b["context"]), enc(b["targets"]), tok.encode(b["future"])
            t = torch.randint(0, diffusion.num_timesteps, (B,), generator=g)
            noise = torch.randn(x0.shape, generator=g)
            with_anchor = lambda xt, tt: acdit(xt, tt, b["actions"], b["rel_t"], ctx, future=fut,  # noqa: E731
                                               actions_inv=b["actions_inv"], rel_t_future=b["rel_t_future"],
                                               mask_past=b["mask_past"], mask_future=b["mask_future"])
            res["acdit (anchor + masks)"].append(diffusion.training_losses(with_anchor, x0, t, noise)["mse"])
            no_anchor = lambda xt, tt: acdit(xt, tt, b["actions"], b["rel_t"], ctx)  # noqa: E731
            res["acdit (no future anchor)"].append(diffusion.training_losses(no_anchor, x0, t, noise)["mse"])
            K = x0.shape[1]
            for path, m in cdits.items():
                one_shot = lambda xt, tt, m=m: m(xt, tt, b["actions"].flatten(0, 1), ctx.repeat_interleave(K, 0),  # noqa: E731
                                                 b["rel_t"].flatten(0, 1))
                mse = diffusion.training_losses(one_shot, x0.flatten(0, 1), t.repeat_interleave(K),
                                                noise.flatten(0, 1))["mse"]
                res[path].append(mse.view(B, K).mean(1))
    res = {name: torch.cat(v) for name, v in res.items()}
    for name, v in res.items():
        print(f"{name:60s} {diffusion.prediction}-MSE {v.mean():.4f} +- {v.std() / len(v) ** 0.5:.4f} (n={len(v)})")
    # Paired over the same samples, x_t and noise: the part of the error the anchor removes.
    d = res["acdit (no future anchor)"] - res["acdit (anchor + masks)"]
    print(f"{'paired: no-anchor minus anchor':60s} {d.mean():.4f} +- {d.std() / len(d) ** 0.5:.4f} "
          f"({(d.mean() / res['acdit (no future anchor)'].mean()):.1%} of the no-anchor error)")
    return res


if __name__ == "__main__":
    main()
