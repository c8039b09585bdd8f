"""The results file of one evaluation run (`results.json`) and the aggregation of seeds.

Schema `drnwm-eval/1` (plain JSON):

    {"schema": "drnwm-eval/1", "name": "NWM (AR)", "config": {...how it was made...},
     "horizons": [1, 2, 4, 8, 16],                       # seconds
     "protocols": {
        "rollout": {"perceptual": {"1": {"lpips": M, "fid": M, "kid": M, "psnr": M, "incep_pool": M, ...}, ...},
                    "geometric":  {"1": {"ed": M, "se": M, "gt_reproj": M, "flow_epe": M}, ...},
                    "met3r":      {"1": M, ...},
                    "n_cases": N, "cases": [[traj, time], ...],          # the cases, in order
                    "per_case": {"1": {"psnr": [[seed values] per case], ...}, ...},
                    "references": {"copy_last": {"perceptual", "geometric", "per_case", "note"},
                                   "oracle": {...same...}},             # synthetic world only
                    "paired": {"copy_last": {"1": {"psnr": P, ...}, ...}}},
        "time":    {...same layout...},
        "planning": {"ate": M, "fde": M, "rpe": M, "lpips": M}},
     "unavailable": {"lpips": "reason", ...},
     "notes": [...], "wall_s": seconds}

M is {"mean", "std", "per_seed": [...], "n"} (std: the sample standard deviation over sampling
seeds, ddof 1, NaN with fewer than two finite seeds; n = frames or cases per seed) or {"unavailable": reason}; FID's M carries a "warning" when N < 2048, KID's its
"subset_std" / "subset_size". P is `drnwm.eval.stats.paired_difference(model, reference)`: {"diff"
(model - reference, the metric's own sign), "ci_low", "ci_high" (paired bootstrap 95 % CI over
cases), "win_rate" (share of cases where the model is better, ties 1/2), "wins", "ties", "losses",
"n_cases", "a_mean", "b_mean", "ratio", ...}. Set metrics (FID, KID) have no per-case values and
so no paired CI. "psnr_cap_db": PSNR is capped at 50 dB per frame.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from drnwm.errors import DataError
from drnwm.utils.io import atomic_write_json

SCHEMA = "drnwm-eval/1"

# name -> (label, lower is better)
METRICS = {
    "lpips": ("LPIPS", True), "dreamsim": ("DreamSim", True), "fid": ("FID", True),
    "kid": ("KID", True), "psnr": ("PSNR", False), "ssim": ("SSIM", False),
    "incep_pool": ("Inception feature distance (pool3 cosine)", True),
    "incep_mixed": ("Inception feature distance (Mixed_6e cosine)", True),
    "ed": ("ED", True), "se": ("SE", True), "gt_reproj": ("GT-RE (px)", True),
    "flow_epe": ("Flow EPE (px)", True),
    "met3r": ("MEt3R", True),
    "ate": ("ATE", True), "fde": ("FDE", True), "rpe": ("RPE", True),
}


def aggregate(per_seed: list[float], n: int) -> dict:
    """Mean and spread over seeds of one metric (NaN seeds are dropped).

    "std" is the SAMPLE standard deviation (ddof = 1): with 3 seeds the population std (ddof 0)
    is sqrt(2/3) = 0.82 of it, i.e. 18 % smaller. It is NaN with fewer than two finite seeds.
    """
    # None is how results.json stores a NaN seed (`_clean`): a merged / re-read run passes it back
    vals = [math.nan if v is None else float(v) for v in per_seed]
    finite = [v for v in vals if math.isfinite(v)]
    if not finite:
        return {"mean": math.nan, "std": math.nan, "per_seed": vals, "n": int(n)}
    std = float(np.std(finite, ddof=1)) if len(finite) > 1 else math.nan
    return {"mean": float(np.mean(finite)), "std": std, "per_seed": vals, "n": int(n)}


def unavailable(reason: str) -> dict:
    return {"unavailable": reason}


def is_number(m) -> bool:
    return isinstance(m, dict) and "mean" in m and m["mean"] is not None and math.isfinite(m["mean"])


def _clean(obj):
    """NaN/inf -> None so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    return obj


def save_results(path: str | os.PathLike, results: dict) -> None:
    results = dict(results)
    results.setdefault("schema", SCHEMA)
    atomic_write_json(path, _clean(results))


def load_results(path: str | os.PathLike) -> dict:
    """A results.json file, or a run folder holding one."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    if not p.is_file():
        raise DataError(f"{path}: no results.json (run `drnwm eval` first)")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{p}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise DataError(f"{p}: not a drnwm eval results file (schema {data.get('schema') if isinstance(data, dict) else None!r})")
    data["_path"] = str(p)
    return data
