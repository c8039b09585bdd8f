"""The results file of one evaluation run (`results.json`) and the aggregation of seeds.

Schema `drnwm-eval/1` (plain JSON):

    {"schema": "drnwm-eval/1", "name": "NWM (AR)", "config": {...how it was made...},
     "horizons": [1, 2, 4, 8, 16],                       # seconds
     "protocols": {
        "rollout": {"perceptual": {"1": {"lpips": M, "fid": M, "kid": M, "psnr": M, "incep_pool": M, ...}, ...},
                    "geometric":  {"1": {"ed": M, "se": M, "gt_reproj": M, "flow_epe": M}, ...},
                    "met3r":      {"1": M, ...},
                    "n_cases": N, "cases": [[traj, time], ...],          # the cases, in order
                    "data_sha256": "...",   # contents of the frames / poses the cases read (eval merge)
                    "per_case": {"1": {"psnr": [[seed values] per case], ...}, ...},
                    "references": {"copy_last": {"perceptual", "geometric", "per_case", "note"},
                                   "oracle": {...same...}},             # synthetic world only
                    "paired": {"copy_last": {"1": {"psnr": P, ...}, ...}}},
        "time":    {...same layout...},
        "planning": {"ate": M, "fde": M, "rpe": M, "lpips": M,
                     "planning_cost": {"wm_calls": {"mean", "median"}, "wm_frames": ..., "plan_wall_s": ...,
                                       "per_case": {"wm_calls": [[seed values] per case], ...}}}},
                     # what planning a case cost: drnwm.planning.evaluate
     "unavailable": {"lpips": "reason", ...},
     "notes": [...], "wall_s": seconds}

M is {"mean", "std", "per_seed": [...], "n"} (std: the sample standard deviation over sampling
seeds, ddof 1, NaN with fewer than two finite seeds; n = frames or cases per seed) or {"unavailable": reason}; FID's M carries a "warning" when N < 2048, KID's its
"subset_std" / "subset_size". P is `drnwm.metrics.stats.paired_difference(model, reference)`: {"diff"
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
    "ed": ("ED (mean)", True), "se": ("SE (mean)", True), "gt_reproj": ("GT-RE (px)", True),
    "ed_median": ("ED (median)", True), "se_median": ("SE (median)", True),
    "epi_inliers": ("matches within 8 px of the line", False), "matched": ("cases with >= 8 matches", False),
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


def _is_value(v) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def _is_case_grid(vals, n_cases: int | None, n_seeds: int | None) -> bool:
    """per_case[h][m]: a list of n_cases lists of n_seeds numbers (a None count is not checked)."""
    return isinstance(vals, list) and (n_cases is None or len(vals) == n_cases) and all(
        isinstance(v, list) and (n_seeds is None or len(v) == n_seeds) and all(map(_is_value, v)) for v in vals)


def _is_metric_cell(cell) -> bool:
    """A metric cell (`aggregate` / `unavailable`): a mapping whose mean / std / per_seed are numbers."""
    return isinstance(cell, dict) and all(_is_value(cell[k]) for k in ("mean", "std") if k in cell) and (
        "per_seed" not in cell or (isinstance(cell["per_seed"], list) and all(map(_is_value, cell["per_seed"]))))


def check_structure(r: dict, where, strict: bool = False) -> None:
    """The parts of a results.json that merge / compare / report read, checked once: a hand-edited or
    truncated file is a DataError naming what is wrong, never a traceback deep in a table or a
    silently partial merge (per-case lists of other lengths than the cases x seeds, a metric cell
    whose mean is a string). `strict` (merge) also requires config.seeds and every section's cases
    and per_case. Planning sections have their own layout and are not checked here."""

    def bad(what):
        raise DataError(f"{where}: malformed results.json: {what}")

    cfg = r.get("config", {})
    seeds = cfg.get("seeds") if isinstance(cfg, dict) else None
    if not isinstance(cfg, dict) or (seeds is not None and not isinstance(seeds, list)) or (strict and not seeds):
        bad("config.seeds missing or not a list")
    if not isinstance(r.get("protocols"), dict) or not isinstance(r.get("horizons"), list):
        bad("protocols / horizons missing")
    for p, sec in r["protocols"].items():
        if p == "planning":
            continue
        if not isinstance(sec, dict):
            bad(f"protocol {p!r} is not a mapping")
        cases, per_case = sec.get("cases"), sec.get("per_case")
        if (cases is not None and not isinstance(cases, list)) or (per_case is not None and not isinstance(per_case, dict)) \
                or (strict and (cases is None or per_case is None)):
            bad(f"protocol {p!r} has no cases / per_case")
        for h, mets in (per_case or {}).items():
            if not isinstance(mets, dict):
                bad(f"{p} per_case[{h!r}] is not a mapping")
            for m, vals in mets.items():
                if not _is_case_grid(vals, None if cases is None else len(cases), None if seeds is None else len(seeds)):
                    bad(f"{p} per_case[{h!r}][{m!r}] is not {len(cases or [])} cases x {len(seeds or [])} seeds "
                        "of numbers")
        refs = sec.get("references") or {}
        if not isinstance(refs, dict):
            bad(f"{p} references is not a mapping")
        for prefix, row in [("", sec)] + [(f"references.{k}.", v) for k, v in refs.items()]:
            for key in ("perceptual", "geometric"):
                cells = row.get(key, {}) if isinstance(row, dict) else None
                if not isinstance(cells, dict) or not all(isinstance(ms, dict) for ms in cells.values()):
                    bad(f"{p} {prefix}{key} is not a mapping of horizons to metrics")
                for h, ms in cells.items():
                    for m, cell in ms.items():
                        if not _is_metric_cell(cell):
                            bad(f"{p} {prefix}{key}[{h!r}][{m!r}] is not a metric cell of numbers")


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
    check_structure(data, p)
    return data
