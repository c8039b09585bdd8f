"""Does a CDiT use its context and its actions? The held-out conditioning probe of
`drnwm.train.diagnostics` on a training checkpoint (its EMA and its raw weights) or an exported folder.

    python scripts/conditioning_probe.py runs/base-A/checkpoint.pt [--data DIR] [--split test] [--n 128]

Prints x0-MSE at t in [500, 1000) with the true context / another sample's context / another
sample's action, and copy-last, on the same held-out samples and noise; gaps = swapped / true.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="training checkpoint.pt (EMA and raw weights) or an exported folder")
    ap.add_argument("--data", default=None, help="dataset (default: the run's data.root)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)

    from drnwm.models import CDiT, from_pretrained
    from drnwm.models.cdit import CDiTConfig
    from drnwm.train import checkpoint as ckpt_io
    from drnwm.train.config import config_from_dict
    from drnwm.train.diagnostics import ConditioningProbe
    from drnwm.train.recipes import CDiTStep, build_diffusion, build_tokenizer_from, oneshot_samples, open_dataset

    models = {}
    if a.checkpoint.is_dir():
        model, cfg_json = from_pretrained(a.checkpoint)
        train_cfg = (cfg_json.get("training") or {}).get("config")
        cfg = config_from_dict(train_cfg) if train_cfg else None
        if cfg is None:
            raise SystemExit(f"{a.checkpoint}: no training config in config.json; pass a training checkpoint")
        models["export"] = model.float()
    else:
        ck = ckpt_io.load_checkpoint(a.checkpoint)
        cfg = config_from_dict(ck["config"])
        mcfg = CDiTConfig.from_dict(ck["dataset_meta"]["model"]["config"])
        for which in ("ema", "model"):
            m = CDiT(mcfg)
            m.load_state_dict(ck[which])
            models[which] = m
        print(f"{a.checkpoint}: step {ck['step']}")
    if a.data:
        cfg.data.root = a.data
    tok = build_tokenizer_from(cfg)
    ds = open_dataset(cfg)
    diffusion = build_diffusion(cfg)
    step = CDiTStep(None, diffusion, tok, cfg.train.seed, cfg.tokenizer.sample, False)
    probe = ConditioningProbe(oneshot_samples(cfg, ds, a.split, None, seed=12345), a.n, diffusion,
                              lambda b: step.flatten(b)[1:3])
    for name, m in models.items():
        print(name, json.dumps({k: round(v, 4) for k, v in probe(m).items()}))


if __name__ == "__main__":
    main()
