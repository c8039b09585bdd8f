"""Scoring predicted frames against the cases' ground truth, for the time and rollout protocols.

`score_predictions` computes every metric per horizon (mean and std over sampling seeds, and the
per-case values the paired statistics need) in two stages: `score_cases` (every per-case value and
the Inception features of a block of cases; under torchrun each rank scores its block) and
`summarize_scores` (the means over the cases and FID / KID over the whole set, on the merged blocks:
`merge_scores`); `reference_predictions` makes the reference rows
scored beside the model through the SAME tokenizer and metrics (copy-last, and the oracle on the
synthetic world); `paired_vs` gives the model's paired difference to a reference row with its
bootstrap CI over cases (`drnwm.metrics.stats`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from drnwm.eval import drift
from drnwm.eval.flow import flow_error
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.results import METRICS, aggregate, unavailable
from drnwm.matching.sift import SiftMatcher
from drnwm.metrics.perceptual import FID_MIN_SAMPLES
from drnwm.metrics.stats import N_RESAMPLES, paired_difference
from drnwm.rollout.oracle import OracleWorldModel
from drnwm.synthetic.ground_truth import GroundTruthGeometry

# robust protocol first: per-case medians, the share of matches within 8 px of the commanded line,
# and the share of cases with >= 8 matches (read beside every geometric figure: the others are over
# the matched cases only); then the per-case means of the matches (the paper's ED / SE)
GEOMETRIC_KEYS = ("se_median", "ed_median", "epi_inliers", "matched", "ed", "se", "gt_reproj", "flow_epe")
EPIPOLAR_KEYS = ("se_median", "ed_median", "epi_inliers", "matched", "ed", "se")
FID_FEW = (f"too few samples for FID (N={{n}} < {FID_MIN_SAMPLES} per set: the 2048-d covariances are rank-deficient "
           "and FID is biased upwards); compare FIDs only at equal N and read KID")


def score_predictions(preds_per_seed: list[dict], cases, h_frames, h_secs, metrics: MetricSet,
                      truth: GroundTruthGeometry, camera, cfg, tag) -> dict:
    """Score predictions against the cases' ground truth, in one process: `summarize_scores` of
    `score_cases` (under torchrun each rank runs `score_cases` on its cases and rank 0 summarizes
    the merged scores).

    preds_per_seed: one {frame offset: (N, 3, H, W)} per sampling seed (one entry for a
    deterministic reference row). -> {"perceptual": {h: {metric: M}}, "geometric": {h: {metric: M}},
    "per_case": {h: {metric: [[value per seed] per case]}}}. Set metrics (FID, KID) are per seed
    only; every other metric is also kept per case for the paired statistics.
    """
    scores = score_cases(preds_per_seed, cases, h_frames, h_secs, metrics, truth, camera, cfg, tag)
    return summarize_scores(scores, len(cases), h_frames, h_secs, metrics, truth, camera, cfg)


def score_cases(preds_per_seed: list[dict], cases, h_frames, h_secs, metrics: MetricSet, truth: GroundTruthGeometry,
                camera, cfg, tag, first_case: int = 0) -> dict:
    """Every per-case value of the predictions of `cases` (N of them), nothing over the set.

    -> {frame offset: {"cells": {metric: (N, seeds) array}, "pools": [{"pred", "gt": (N, 2048)} per
    seed] or None}}: "pools" are the Inception features the set metrics (FID, KID) take.
    `first_case`: the index of cases[0] among all the run's cases (the ground-truth feature cache's
    key, when each rank scores a block of them).
    """
    matcher = None
    n_frames = len(cases)
    n_seeds = len(preds_per_seed)
    out = {}
    for hf, hs in zip(h_frames, h_secs):
        cells: dict[str, np.ndarray] = {}
        pools: list[dict] = []

        def put(name, seed_i, values):
            v = np.asarray(values, dtype=np.float64).reshape(-1)
            cells.setdefault(name, np.full((n_frames, n_seeds), np.nan))[:, seed_i] = v

        gt = torch.stack([c.gt_frames[hf - 1] for c in cases])
        for seed_i, preds in enumerate(preds_per_seed):
            pred = preds[hf]
            for k, v in metrics.per_frame(pred, gt).items():
                put(k, seed_i, v)
            paired, pool = metrics.inception_paired(pred, gt, gt_key=(tag, hf, first_case, n_frames))
            for k, v in paired.items():
                put(k, seed_i, v)
            if pool is not None:
                pools.append(pool)
            if cfg.geometric and camera is not None:
                if matcher is None:
                    matcher = SiftMatcher()
                epi, res = {k: [] for k in EPIPOLAR_KEYS}, []
                for c, p in tqdm(list(zip(cases, pred)), desc=f"{tag} {hs:g} s: geometric metrics", unit="case",
                                 disable=not cfg.progress, leave=False):
                    mt = drift.match_upscaled(matcher, c.context[-1], p)
                    e = drift.epipolar_errors(c.context[-1], p, c.pose_at(0), c.pose_at(hf), camera, matches=mt)
                    for k in EPIPOLAR_KEYS:
                        epi[k].append(e[k])
                    if truth.available:
                        g = drift.gt_reprojection_error(c.context[-1], truth.depth(c.pose_at(0)), p, c.pose_at(0),
                                                        c.pose_at(hf), camera, truth.depth(c.pose_at(hf)), matches=mt)
                        res.append(g["gt_reproj"])
                for k, v in epi.items():
                    put(k, seed_i, v)
                if truth.available:
                    put("gt_reproj", seed_i, res)
            if cfg.flow and camera is not None and truth.available:
                put("flow_epe", seed_i, [flow_error(c.context[-1], p, truth.depth(c.pose_at(0)), c.pose_at(0),
                                                    c.pose_at(hf), camera, truth.depth(c.pose_at(hf)))["flow_epe"]
                                         for c, p in zip(cases, pred)])
        out[hf] = {"cells": cells, "pools": pools or None}
    return out


def merge_scores(blocks: list[dict | None]) -> dict:
    """`score_cases` of consecutive blocks of cases (None: a block without cases) -> the scores of
    all of them, in block order."""
    blocks = [b for b in blocks if b is not None]
    out = {}
    for hf, first in blocks[0].items():
        parts = [b[hf] for b in blocks]
        cells = {k: np.concatenate([p["cells"][k] for p in parts]) for k in first["cells"]}
        pools = None
        if first["pools"] is not None:
            pools = [{side: np.concatenate([p["pools"][i][side] for p in parts]) for side in ("pred", "gt")}
                     for i in range(len(first["pools"]))]
        out[hf] = {"cells": cells, "pools": pools}
    return out


def summarize_scores(scores: dict, n_cases: int, h_frames, h_secs, metrics: MetricSet, truth: GroundTruthGeometry,
                     camera, cfg) -> dict:
    """`score_cases` of all the cases -> {"perceptual", "geometric", "per_case"} (`score_predictions`):
    per seed the mean over the cases of every per-case metric, and FID / KID over the whole set."""
    perceptual, geometric, per_case = {}, {}, {}
    for hf, hs in zip(h_frames, h_secs):
        cells, pools = scores[hf]["cells"], scores[hf]["pools"]
        per_seed: dict[str, list[float]] = {}
        extra: dict[str, list] = {}
        for name, cell in cells.items():
            columns = (np.ascontiguousarray(cell[:, i]) for i in range(cell.shape[1]))  # one seed's values
            per_seed[name] = [float(np.nanmean(v)) if np.isfinite(v).any() else math.nan for v in columns]
        for pool in pools or []:
            sets = metrics.set_metrics(pool["pred"], pool["gt"])
            for k in ("fid", "kid"):
                if k in sets:
                    per_seed.setdefault(k, []).append(sets[k])
            if "kid" in sets:
                extra.setdefault("kid_subset_std", []).append(sets["kid_subset_std"])
                extra.setdefault("kid_subset_size", []).append(sets["kid_subset_size"])
        key = f"{hs:g}"
        perceptual[key] = {k: aggregate(v, n_cases) for k, v in per_seed.items() if k not in GEOMETRIC_KEYS}
        if "fid" in perceptual[key]:
            if n_cases < 2:
                perceptual[key]["fid"] = unavailable(f"FID needs at least 2 cases per horizon, got {n_cases}")
                perceptual[key].pop("kid", None)
            elif n_cases < FID_MIN_SAMPLES:
                perceptual[key]["fid"]["warning"] = FID_FEW.format(n=n_cases)
        if "kid" in perceptual[key]:
            perceptual[key]["kid"].update({"subset_std": extra.get("kid_subset_std", []),
                                           "subset_size": (extra.get("kid_subset_size") or [None])[0]})
        for name in ("lpips", "dreamsim", "fid", "kid", "incep_pool", "incep_mixed"):
            if name not in perceptual[key]:
                perceptual[key][name] = unavailable(metrics.unavailable().get(name, "not computed"))
        geo = {k: aggregate(v, n_cases) for k, v in per_seed.items() if k in GEOMETRIC_KEYS}
        if cfg.geometric and camera is None:
            geo.update({k: unavailable("no camera for this dataset") for k in EPIPOLAR_KEYS})
        if cfg.geometric and camera is not None and not truth.available:
            geo["gt_reproj"] = unavailable(truth.reason)
        if cfg.flow and (camera is None or not truth.available):
            geo["flow_epe"] = unavailable(truth.reason if camera is not None else "no camera for this dataset")
        geometric[key] = geo
        per_case[key] = {k: v.tolist() for k, v in cells.items()}
    return {"perceptual": perceptual, "geometric": geometric, "per_case": per_case}


def predictions_by_horizon(results_per_seed, h_frames) -> list[dict]:
    """Rollout results (one list of case results per seed) -> one {frame offset: (N, 3, H, W)}
    per seed."""
    return [{hf: torch.stack([r.frame(hf) for r in results]) for hf in h_frames} for results in results_per_seed]


def tokenizer_roundtrip(wm, images: torch.Tensor, batch: int = 32) -> tuple[torch.Tensor, str]:
    """`images` through the world model's tokenizer (encode, then decode; deterministic: the
    posterior mean for a VAE), or unchanged when it has none. -> (images, description)."""
    tok = getattr(wm, "tokenizer", None)
    if tok is None:
        return images, "as is (the world model has no tokenizer)"
    device = getattr(wm, "device", torch.device("cpu"))
    dtype = getattr(wm, "dtype", torch.float32)
    out = []
    with torch.no_grad():
        for i in range(0, images.shape[0], batch):
            lat = tok.encode(images[i:i + batch].to(device, dtype))
            out.append(tok.decode(lat).float().cpu().clamp(-1, 1))
    return torch.cat(out) if out else images, f"through the model's tokenizer ({getattr(tok, 'name', type(tok).__name__)}: encode + decode)"


def reference_predictions(wm, cases, h_frames, root: Path, image_size: int) -> dict:
    """The reference rows scored beside the model, each through the model's tokenizer:
    - copy_last: the last context frame, for every horizon (prediction = no motion at all);
    - oracle (synthetic world only): the world rendered at the commanded pose (the best any model
      can do through this tokenizer: its reconstruction bound).
    -> {name: {"preds": [{frame offset: (N, 3, H, W)}], "note": str}}."""
    out = {}
    last, how = tokenizer_roundtrip(wm, torch.stack([c.context[-1] for c in cases]))
    out["copy_last"] = {"preds": [{hf: last for hf in h_frames}],
                        "note": f"copy-last: the last context frame {how}, for every horizon"}
    if (Path(root) / "world.json").is_file():
        try:
            oracle = OracleWorldModel.from_dir(root, image_size)
        except Exception as e:  # noqa: BLE001 - the oracle row is optional; say why it is missing
            out["oracle_unavailable"] = str(e)
        else:
            preds = {}
            for hf in h_frames:
                frames = oracle.render(torch.stack([c.pose_at(hf) for c in cases]).double()).float()
                preds[hf], _ = tokenizer_roundtrip(wm, frames)
            out["oracle"] = {"preds": [preds], "note": f"oracle: the world rendered at the commanded pose {how}"}
    return out


def paired_vs(model: dict, ref: dict, n_resamples: int = N_RESAMPLES) -> dict:
    """{h: {metric: paired_difference(model, ref)}} over every per-case metric both rows have."""
    out = {}
    for h, mets in model.get("per_case", {}).items():
        rh = ref.get("per_case", {}).get(h, {})
        row = {}
        for m, vals in mets.items():
            if m in rh and len(vals) == len(rh[m]) and len(vals) >= 2:
                row[m] = paired_difference(vals, rh[m], METRICS[m][1], n_resamples=n_resamples)
        out[h] = row
    return out
