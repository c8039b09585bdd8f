"""Paired statistics over evaluation cases: bootstrap CI of a mean difference, and the win rate.

Every difference the report tables show (a model vs the copy-last baseline, method A vs B in
`drnwm eval compare`) is PAIRED: both sides were scored on the same cases (same trajectory window,
same ground truth). The unit of resampling is the CASE, not the frame or the seed:

1. per-case values (cases, seeds) are averaged over seeds within each case (NaN seeds skipped;
   a side with one value per case, e.g. a deterministic baseline, is used as is);
2. d_i = a_i - b_i per case; cases where either side is NaN are dropped (counted in `n_cases`);
3. the 95 % CI of mean(d) is scipy's percentile bootstrap over cases (`scipy.stats.bootstrap`,
   2000 resamples, seeded: the same inputs give the same interval), given only with at least
   `MIN_CI_CASES` usable cases: over a handful of cases a percentile bootstrap covers far less
   than 95 % (2 cases have 3 distinct resample means), and a metric that is often undefined
   (GT-RE on generated frames) would otherwise print a starred CI over 2 cases;
4. the win rate is the fraction of cases where `a` is better than `b` (direction given by the
   metric), ties counting one half; wins / ties / losses are also returned.

Seeds are averaged first because the seeds of one case share its context and ground truth: they
are not independent samples of the case population.

`fmt_paired` writes a paired difference as every table shows it (the eval reports, `drnwm plan
compare`). This module sits below evaluation and planning so that both use it.
"""

from __future__ import annotations

import math

import numpy as np

N_RESAMPLES = 2000
CONFIDENCE = 0.95
MIN_CI_CASES = 10


def case_means(values) -> np.ndarray:
    """(cases,) or (cases, seeds) -> (cases,) mean over seeds (NaN seeds skipped; all-NaN -> NaN)."""
    a = np.asarray(values, dtype=np.float64)
    if a.ndim == 1:
        return a
    if a.ndim != 2:
        raise ValueError(f"per-case values must be (cases,) or (cases, seeds), got shape {a.shape}")
    finite = np.isfinite(a)
    n = finite.sum(1)
    s = np.where(finite, a, 0.0).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _paired(a, b) -> tuple[np.ndarray, np.ndarray]:
    ma, mb = case_means(a), case_means(b)
    if ma.shape != mb.shape:
        raise ValueError(f"paired values need the same cases: {ma.shape[0]} vs {mb.shape[0]}")
    ok = np.isfinite(ma) & np.isfinite(mb)
    return ma[ok], mb[ok]


def bootstrap_ci(diffs, n_resamples: int = N_RESAMPLES, confidence: float = CONFIDENCE,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of `diffs` (cases,), resampling cases (scipy.stats.bootstrap).

    NaN bounds with fewer than 2 values; (d, d) when every value is d.
    """
    d = np.asarray(diffs, dtype=np.float64)
    if d.size < 2:
        return math.nan, math.nan
    if np.all(d == d[0]):
        return float(d[0]), float(d[0])
    # lazy: scipy.stats takes about a second to import; only the bootstrap needs it
    from scipy.stats import bootstrap

    res = bootstrap((d,), np.mean, n_resamples=n_resamples, confidence_level=confidence, method="percentile",
                    vectorized=True, rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def relative_reduction_ci(a, b, n_resamples: int = N_RESAMPLES, confidence: float = CONFIDENCE,
                          seed: int = 0) -> tuple[float, float, float]:
    """The share of `a`'s mean that `b` removes, 1 - mean(b) / mean(a), with its paired percentile
    bootstrap CI over cases (scipy.stats.bootstrap, the cases resampled jointly): (value, low, high).

    a, b: per-case values (cases,) of an error metric, the same cases in the same order.
    NaN bounds with fewer than 2 cases.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    value = float(1.0 - b.mean() / a.mean()) if a.size else math.nan
    if a.size < 2:
        return value, math.nan, math.nan
    from scipy.stats import bootstrap

    res = bootstrap((a, b), lambda x, y, axis=-1: 1.0 - y.mean(axis) / x.mean(axis), paired=True,
                    vectorized=True, n_resamples=n_resamples, confidence_level=confidence, method="percentile",
                    rng=np.random.default_rng(seed))
    return value, float(res.confidence_interval.low), float(res.confidence_interval.high)


def seeds_and_cases_relative_ci(a, b, n_resamples: int = N_RESAMPLES, confidence: float = CONFIDENCE,
                                seed: int = 0) -> tuple[float, float]:
    """CI of mean(b) / mean(a) - 1 when each arm is several trained models: a (cases, Sa), b (cases,
    Sb) per-case values of each arm's training seeds. Each resample draws each arm's seeds with
    replacement (Sa and Sb of them), then the cases jointly, so the interval holds the spread of
    training as well as that of the cases (a two-level percentile bootstrap; with two seeds an arm
    it is a coarse estimate of the training spread). -> (low, high)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or len(a) != len(b) or len(a) < 2:
        raise ValueError(f"a (cases, Sa) and b (cases, Sb) of the same cases, got {a.shape} and {b.shape}")
    rng = np.random.default_rng(seed)
    n = len(a)
    out = np.empty(n_resamples)
    for r in range(n_resamples):
        ia, ib = rng.integers(0, a.shape[1], a.shape[1]), rng.integers(0, b.shape[1], b.shape[1])
        i = rng.integers(0, n, n)
        out[r] = b[i][:, ib].mean() / a[i][:, ia].mean() - 1.0
    lo, hi = np.percentile(out, [50 * (1 - confidence), 50 * (1 + confidence)])
    return float(lo), float(hi)


def win_rate(a, b, lower_is_better: bool) -> dict:
    """Share of cases where `a` beats `b` (ties = 1/2). a, b: (cases,) or (cases, seeds).

    -> {"win_rate", "wins", "ties", "losses", "n_cases"}; win_rate NaN with no usable case.
    """
    ma, mb = _paired(a, b)
    better = ma < mb if lower_is_better else ma > mb
    ties = ma == mb
    wins, n_ties = int(better.sum()), int(ties.sum())
    n = int(ma.size)
    rate = (wins + 0.5 * n_ties) / n if n else math.nan
    return {"win_rate": float(rate), "wins": wins, "ties": n_ties, "losses": n - wins - n_ties, "n_cases": n}


def paired_difference(a, b, lower_is_better: bool, n_resamples: int = N_RESAMPLES,
                      confidence: float = CONFIDENCE, seed: int = 0, min_cases: int = MIN_CI_CASES) -> dict:
    """Paired comparison of `a` against `b` over cases (module doc).

    a, b: per-case values (cases,) or (cases, seeds), the same cases in the same order.
    Returns {"diff": mean of a - b over cases, "ci_low", "ci_high", "win_rate", "wins", "ties",
    "losses", "n_cases", "a_mean", "b_mean", "ratio": a_mean / b_mean, "lower_is_better",
    "confidence", "n_resamples", "method"}. `diff` keeps the metric's sign (for PSNR a positive diff
    is better, for an error a negative one); `win_rate` already accounts for the direction.
    With fewer than `min_cases` usable cases the CI bounds are NaN (module doc, step 3).
    """
    ma, mb = _paired(a, b)
    d = ma - mb
    lo, hi = bootstrap_ci(d, n_resamples, confidence, seed) if d.size >= min_cases else (math.nan, math.nan)
    out = {"diff": float(d.mean()) if d.size else math.nan, "ci_low": lo, "ci_high": hi}
    out.update(win_rate(ma, mb, lower_is_better))
    a_mean = float(ma.mean()) if ma.size else math.nan
    b_mean = float(mb.mean()) if mb.size else math.nan
    out.update({"a_mean": a_mean, "b_mean": b_mean,
                "ratio": a_mean / b_mean if ma.size and b_mean != 0 else math.nan,
                "lower_is_better": bool(lower_is_better), "confidence": confidence, "n_resamples": n_resamples,
                "method": "paired percentile bootstrap over cases (seeds averaged within a case)"})
    return out


def ci_excludes_zero(pd: dict) -> bool:
    lo, hi = pd.get("ci_low"), pd.get("ci_high")
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return False
    return lo > 0 or hi < 0


def fmt_paired(pd: dict | None, digits: int = 3) -> tuple[str, str]:
    """("diff [lo, hi]" with a * when the CI excludes 0, "win% (wins/n)") of a `paired_difference`;
    ("-", "-") without a finite difference, "(no CI: n cases)" under `MIN_CI_CASES` cases."""
    if not pd or pd.get("diff") is None or not math.isfinite(pd["diff"]):
        return "-", "-"
    lo, hi = pd.get("ci_low"), pd.get("ci_high")
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        ci = f" [{lo:+.{digits}f}, {hi:+.{digits}f}]"
    else:
        n = pd.get("n_cases", 0)
        ci = f" (no CI: {n} case{'s' if n != 1 else ''})" if n < MIN_CI_CASES else ""
    star = "*" if ci_excludes_zero(pd) else ""
    wr = pd.get("win_rate")
    win = "-" if wr is None or not math.isfinite(wr) else \
        f"{100 * wr:.0f}% ({pd.get('wins', 0)}+{pd.get('ties', 0)}/2 of {pd.get('n_cases', 0)})" if pd.get("ties") \
        else f"{100 * wr:.0f}% ({pd.get('wins', 0)}/{pd.get('n_cases', 0)})"
    return f"{pd['diff']:+.{digits}f}{ci}{star}", win


def fmt_mean_median(cell, digits: int) -> str:
    """{"mean", "median"} -> "mean / median"; "-" when missing."""
    if not isinstance(cell, dict) or not all(isinstance(cell.get(k), (int, float)) for k in ("mean", "median")):
        return "-"
    return f"{cell['mean']:.{digits}f} / {cell['median']:.{digits}f}"
