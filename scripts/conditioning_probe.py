"""Does a CDiT use its context and its actions? The held-out conditioning probe of
`drnwm.train.diagnostics` on a training checkpoint (its EMA and its raw weights) or an exported folder.

    python scripts/conditioning_probe.py runs/base-A/checkpoint.pt [--data DIR] [--split test] [--n 128]
    python scripts/conditioning_probe.py runs/base-A/checkpoint.pt --compare runs/base-B/checkpoint.pt [--t-range 0,250]

Prints x0-MSE at t in [500, 1000) (--t-range: another timestep range, e.g. 0,250 for the low-noise
steps that add the texture) with the true context / another sample's context / another
sample's action, and copy-last, on the same held-out samples and noise; gaps = swapped / true.
With --compare, also each pair's paired difference of the true-context x0-MSE (A - B) over the
samples, with its 95% bootstrap CI and A's win rate (the samples and noise are the first's).

The samples are the training recipe's (its goal offsets, up to 64 frames ahead or behind), so long
offsets dominate the probe. --offsets LO-HI draws one forward goal per sample, uniform in
[LO, HI] frames ahead instead (e.g. 1-16, the rollouts' 1-4 s): the short-horizon geometry.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def int_pair(text: str, sep: str) -> tuple[int, int] | None:
    """Parse "LO<sep>HI" into (LO, HI); None when it is not two integers."""
    try:
        pair = tuple(int(v) for v in text.split(sep))
    except ValueError:
        return None
    return pair if len(pair) == 2 else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="training checkpoint.pt (EMA and raw weights) or an exported folder")
    ap.add_argument("--data", default=None, help="dataset (default: the run's data.root)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--compare", type=Path, default=None,
                    help="a second checkpoint or folder: paired difference of the true-context x0-MSE")
    ap.add_argument("--t-range", default="500,1000", help="LO,HI: the timesteps t in [LO, HI) probed")
    ap.add_argument("--offsets", default=None,
                    help="LO-HI: one goal uniform in [LO, HI] frames ahead (default: the recipe's offsets)")
    a = ap.parse_args()
    offsets = None
    if a.offsets is not None:
        offsets = int_pair(a.offsets, "-")
        if offsets is None or not 1 <= offsets[0] <= offsets[1]:
            raise SystemExit(f"--offsets must be LO-HI with 1 <= LO <= HI, got {a.offsets!r}")
    t_range = int_pair(a.t_range, ",")
    if t_range is None or not 0 <= t_range[0] < t_range[1]:
        raise SystemExit(f"--t-range must be LO,HI with 0 <= LO < HI, got {a.t_range!r}")
    if a.threads:
        torch.set_num_threads(a.threads)

    from drnwm.data.samples import AnchorSamples
    from drnwm.eval.stats import paired_difference
    from drnwm.models import CDiT, from_pretrained
    from drnwm.models.cdit import CDiTConfig
    from drnwm.train import checkpoint as ckpt_io
    from drnwm.train.config import config_from_dict
    from drnwm.train.diagnostics import ConditioningProbe
    from drnwm.train.recipes import CDiTStep, build_diffusion, build_tokenizer_from, oneshot_samples, open_dataset

    def load(path: Path):
        """({weights name: CDiT}, training config) of a training checkpoint or an exported folder."""
        if path.is_dir():
            model, cfg_json = from_pretrained(path)
            train_cfg = (cfg_json.get("training") or {}).get("config")
            if not train_cfg:
                raise SystemExit(f"{path}: no training config in config.json; pass a training checkpoint")
            return {"export": model.float()}, config_from_dict(train_cfg)
        ck = ckpt_io.load_checkpoint(path)
        mcfg = CDiTConfig.from_dict(ck["dataset_meta"]["model"]["config"])
        models = {}
        for which in ("ema", "model"):
            models[which] = CDiT(mcfg)
            models[which].load_state_dict(ck[which])
        print(f"{path}: step {ck['step']}")
        return models, config_from_dict(ck["config"])

    models, cfg = load(a.checkpoint)
    others = {}
    if a.compare:
        others, other_cfg = load(a.compare)
        # (the tokenizer's path may differ between a run and its export; its kind may not; the loss
        # weighting changes training only, not what an x0 estimate at a given t means)
        schedule = ("num_timesteps", "prediction")
        for part, mine, theirs in (("tokenizer", cfg.tokenizer.name, other_cfg.tokenizer.name),
                                   ("diffusion", [getattr(cfg.diffusion, k) for k in schedule],
                                    [getattr(other_cfg.diffusion, k) for k in schedule])):
            if mine != theirs:
                raise SystemExit(f"{a.compare}: its {part} settings differ from {a.checkpoint}'s; "
                                 "x0-MSE in different latent spaces or noise schedules does not pair")
    if a.data:
        cfg.data.root = a.data
    tok = build_tokenizer_from(cfg)
    ds = open_dataset(cfg)
    diffusion = build_diffusion(cfg)
    if t_range[1] > diffusion.num_timesteps:
        raise SystemExit(f"--t-range {a.t_range}: the schedule has {diffusion.num_timesteps} timesteps")
    step = CDiTStep(None, diffusion, tok, cfg.train.seed, cfg.tokenizer.sample, False)
    if offsets is None:
        samples = oneshot_samples(cfg, ds, a.split, None, seed=12345)
    else:  # one jump from the context to a goal `offsets` frames ahead: the same model inputs
        samples = AnchorSamples(ds, split=a.split, context_size=cfg.data.context_size, seed=12345,
                                jumps=range(offsets[0], offsets[1] + 1), rel_t_scale=cfg.model.rel_t_scale)
    probe = ConditioningProbe(samples, a.n, diffusion, lambda b: step.flatten(b)[1:3], t_range=t_range)
    where = "the recipe's goal offsets" if offsets is None else f"goals {offsets[0]}-{offsets[1]} frames ahead"
    print(f"x0-MSE at t in [{t_range[0]}, {t_range[1]}), {where}")
    per = {}
    for tag, group in (("", models), ("other ", others)):
        for name, m in group.items():
            values = probe.per_sample(m)  # one pass: the summary and the pairing share it
            print(tag + name, json.dumps({k: round(v, 4) for k, v in probe.summary(values).items()}))
            per[tag + name] = values["true"].numpy()
    for name in models:
        for other in others:
            d = paired_difference(per[name], per["other " + other], lower_is_better=True)
            print(f"{name} - other {other}: x0-MSE {d['a_mean']:.4f} - {d['b_mean']:.4f} = {d['diff']:+.4f} "
                  f"[{d['ci_low']:+.4f}, {d['ci_high']:+.4f}] ({100 * (d['ratio'] - 1):+.1f}%), "
                  f"{name} better on {d['wins']}/{d['n_cases']} samples")


if __name__ == "__main__":
    main()
