"""Paper-style tables from saved results (Markdown, CSV, HTML fragments).

Tables follow the paper's layouts:
- Table 1 (perceptual drift): rows horizon x metric (LPIPS, DreamSim, FID, + PSNR, SSIM), one
  column per method, and a Gain (%) column (last method vs the first) when two or more are compared.
- Table 2 (geometric drift): rows horizon x (ED, SE, GT-RE), same columns.
- Table 3 (MEt3R): rows = methods, columns = skips 1 s / 2 s / 4 s.
- Table 4 (planning): rows = methods, columns = ATE, FDE, RPE, LPIPS, and what planning a case cost:
  world-model calls, frames predicted and wall time per case (mean / median;
  `drnwm.planning.evaluate` defines them).
- Table 5 (inference ablation): rows = AR / anchor, columns = horizon x (LPIPS, FID, SE).
- Table 6 (component ablation): rows = (future, mask, chunk) switches, columns = SE per anchor
  interval + average, average LPIPS and FID over horizons.
- Model vs copy-last (per run and protocol, when the run has reference rows): rows horizon x
  metric; columns model, copy-last, oracle, the paired difference model - copy-last with its
  bootstrap 95 % CI over cases, the per-case win rate of the model and model / copy-last.
Cells are "mean ± std" over sampling seeds (std = sample standard deviation, ddof 1; no "±" with
fewer than two finite seeds); a metric that could not run shows "n/a" and the
reason is listed under the table; "†" marks a flagged value (FID with fewer than 2048 samples).
Gain (%) = (base - ours) / base * 100 for lower-is-better metrics and (ours - base) / base * 100
for higher-is-better ones (positive = better). When the first and last runs were scored on the
same cases, Tables 1 / 2 add the paired difference last - first with its 95 % CI and win rate
(`drnwm.metrics.stats`, computed from the per-case values in results.json).
"""

from __future__ import annotations

import csv
import html
import io
import math
from dataclasses import dataclass, field

import numpy as np

from drnwm.eval.results import METRICS, is_number
from drnwm.metrics.stats import MIN_CI_CASES, fmt_mean_median, fmt_paired, paired_difference
from drnwm.planning.evaluate import PLANNING_COST, PLANNING_COST_NOTE

PERCEPTUAL = ["lpips", "dreamsim", "incep_pool", "incep_mixed", "fid", "kid", "psnr", "ssim"]
GEOMETRIC = ["se_median", "ed_median", "epi_inliers", "matched", "ed", "se", "gt_reproj", "flow_epe"]
SET_METRICS = ("fid", "kid")
PLANNING = ["ate", "fde", "rpe", "lpips"]


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    numeric: list[list] = field(default_factory=list)  # same layout, means (for the CSV)
    notes: list[str] = field(default_factory=list)
    csv_header: list[str] | None = None  # when the numeric rows have another layout than `header`

    def markdown(self) -> str:
        out = [f"### {self.title}", "", "| " + " | ".join(self.header) + " |",
               "|" + "|".join("---" for _ in self.header) + "|"]
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        if self.notes:
            out += [""] + [f"- {n}" for n in self.notes]
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.csv_header if (self.csv_header and self.numeric) else self.header)
        for r in (self.numeric or self.rows):
            w.writerow(["" if v is None else v for v in r])
        return buf.getvalue()

    def html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in self.rows)
        notes = "".join(f"<li>{html.escape(n)}</li>" for n in self.notes)
        return (f"<h3>{html.escape(self.title)}</h3><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody>"
                f"</table>" + (f"<ul class='notes'>{notes}</ul>" if notes else ""))


def fmt(m, digits: int = 3) -> str:
    if not isinstance(m, dict):
        return "-"
    if "unavailable" in m:
        return "n/a"
    if not is_number(m):
        return "-"
    flag = " †" if m.get("warning") else ""
    std = m.get("std")
    if std is not None and math.isfinite(std) and len(m.get("per_seed", [])) > 1:
        return f"{m['mean']:.{digits}f} ± {m['std']:.{digits}f}{flag}"
    return f"{m['mean']:.{digits}f}{flag}"


STD_NOTE = "Cells are mean ± the sample standard deviation (ddof = 1) over sampling seeds."


def _digits(metric: str) -> int:
    return {"fid": 2, "psnr": 2, "se": 2, "ed": 2, "se_median": 2, "ed_median": 2, "gt_reproj": 2, "flow_epe": 2, "ate": 2, "fde": 2, "rpe": 3,
            "kid": 4, "incep_pool": 4, "incep_mixed": 4}.get(metric, 3)


PAIRED_NOTE = ("Δ = paired difference of the per-case means (seeds averaged within a case), with its 95 % "
               f"percentile-bootstrap CI over cases (none with fewer than {MIN_CI_CASES} usable cases); * = the CI "
               "excludes 0. Win = share of cases where the first-named side is better (ties count 1/2).")
PSNR_NOTE = "PSNR is capped at 50 dB per frame (identical frames would make the mean infinite)."
FID_NOTE = ("† FID over fewer than 2048 frames per set: biased upwards (rank-deficient 2048-d covariances); "
            "compare FIDs only at equal N and read KID (unbiased) instead.")
INCEP_NOTE = ("Inception feature distance = cosine distance between the prediction's and its ground truth's "
              "features of the FID Inception (pool3, and the Mixed_6e map averaged over positions); a paired "
              "perceptual distance, not LPIPS.")


def _per_case(run, protocol, h, metric):
    return (((((run.get("protocols") or {}).get(protocol) or {}).get("per_case") or {}).get(str(h))) or {}).get(metric)


def _same_cases(a: dict, b: dict, protocol: str) -> bool:
    ca = ((a.get("protocols") or {}).get(protocol) or {}).get("cases")
    cb = ((b.get("protocols") or {}).get(protocol) or {}).get("cases")
    return bool(ca) and ca == cb


def _metric_notes(present) -> list[str]:
    notes = []
    if "psnr" in present:
        notes.append(PSNR_NOTE)
    if any(m in present for m in ("incep_pool", "incep_mixed")):
        notes.append(INCEP_NOTE)
    return notes


def gain(base, ours, lower_is_better: bool) -> float | None:
    if not (is_number(base) and is_number(ours)) or base["mean"] == 0:
        return None
    b, o = base["mean"], ours["mean"]
    return (b - o) / abs(b) * 100.0 if lower_is_better else (o - b) / abs(b) * 100.0


def _mean(m):
    return m["mean"] if is_number(m) else None


def _collect_unavailable(runs, metrics) -> list[str]:
    notes = {}
    for r in runs:
        for k, v in (r.get("unavailable") or {}).items():
            if k in metrics:
                notes.setdefault(k, v)
    return [f"{METRICS.get(k, (k,))[0]} unavailable: {v}" for k, v in notes.items()]


def metric_cell(run, protocol, section, horizon, metric):
    """run["protocols"][protocol][section][str(horizon)][metric], or None where any level is missing."""
    return (((run.get("protocols") or {}).get(protocol) or {}).get(section) or {}).get(str(horizon), {}).get(metric)


def horizons_of(runs, protocol, section) -> list:
    """The horizon keys ("1", "2", ...) of `section` in any of `runs`, in increasing order."""
    hs = set()
    for r in runs:
        hs |= set(((r.get("protocols") or {}).get(protocol) or {}).get(section, {}) or {})
    return sorted(hs, key=float)


def horizon_label(h) -> str:
    """"2" -> "2s", "0.5" -> "0.5s"."""
    f = float(h)
    return f"{int(f)}s" if f == int(f) else f"{f:g}s"


def horizon_table(runs: list[dict], protocol: str, section: str, metrics: list[str], title: str) -> Table:
    """Tables 1 / 2: rows horizon x metric, one column per run, Gain (%) with >= 2 runs."""
    names = [r.get("name", f"run{i}") for i, r in enumerate(runs)]
    with_gain = len(runs) >= 2
    with_paired = with_gain and _same_cases(runs[0], runs[-1], protocol)
    header = ["Horizon", "Metric"] + names + (["Gain (%)"] if with_gain else []) + \
        ([f"Δ {names[-1]} − {names[0]} [95% CI]", f"Win ({names[-1]})"] if with_paired else [])
    flagged = False
    rows, numeric = [], []
    present = [m for m in metrics if any(metric_cell(r, protocol, section, h, m) is not None
                                         for r in runs for h in horizons_of(runs, protocol, section))]
    for h in horizons_of(runs, protocol, section):
        for m in present:
            label, lower = METRICS[m]
            arrow = "↓" if lower else "↑"
            cells = [metric_cell(r, protocol, section, h, m) for r in runs]
            row = [horizon_label(h), f"{label} {arrow}"] + [fmt(c, _digits(m)) for c in cells]
            nrow = [horizon_label(h), label] + [_mean(c) for c in cells]
            flagged |= any(isinstance(c, dict) and c.get("warning") for c in cells)
            if with_gain:
                g = gain(cells[0], cells[-1], lower)
                row.append("-" if g is None else f"{g:.1f}")
                nrow.append(g)
            if with_paired:
                a, b = _per_case(runs[-1], protocol, h, m), _per_case(runs[0], protocol, h, m)
                pd = paired_difference(a, b, lower) if a is not None and b is not None and len(a) == len(b) >= 2 else None
                d, w = fmt_paired(pd, _digits(m))
                row += [d, w]
                nrow += [None if pd is None else pd["diff"], None if pd is None else pd["win_rate"]]
            rows.append(row)
            numeric.append(nrow)
    notes = _collect_unavailable(runs, present) + _metric_notes(present)
    if flagged:
        notes.append(FID_NOTE)
    if with_gain:
        notes.append(f"Gain (%): {names[-1]} relative to {names[0]} (positive = better).")
    if with_paired:
        notes.append(PAIRED_NOTE + f" Set metrics (FID, KID) have no per-case values: no Δ.")
    elif with_gain:
        notes.append(f"No paired CI: {names[0]} and {names[-1]} were not scored on the same recorded cases.")
    return Table(title, header, rows, numeric, notes)


def baseline_table(run: dict, protocol: str) -> Table | None:
    """Model vs the copy-last reference (and the oracle) of one run: None when the run has none."""
    sec = (run.get("protocols") or {}).get(protocol) or {}
    refs = sec.get("references") or {}
    if "copy_last" not in refs:
        return None
    paired = (sec.get("paired") or {}).get("copy_last") or {}
    with_oracle = "oracle" in refs
    header = ["Horizon", "Metric", "Model", "Copy-last"] + (["Oracle"] if with_oracle else []) + \
        ["Δ model − copy-last [95% CI]", "Win (model)", "Model / copy-last"]
    rows, numeric = [], []
    hs = sorted(set(sec.get("perceptual") or {}) | set(sec.get("geometric") or {}), key=float)
    present = []
    flagged = False
    for h in hs:
        for section, metrics in (("perceptual", PERCEPTUAL), ("geometric", GEOMETRIC)):
            for m in metrics:
                cell = ((sec.get(section) or {}).get(h) or {}).get(m)
                if not is_number(cell):
                    continue
                present.append(m)
                label, lower = METRICS[m]
                ref = lambda name: (((refs.get(name) or {}).get(section) or {}).get(h) or {}).get(m)  # noqa: E731
                cl, orc = ref("copy_last"), ref("oracle")
                flagged |= any(isinstance(c, dict) and c.get("warning") for c in (cell, cl, orc))
                dg = _digits(m)
                pd = paired.get(h, {}).get(m)
                d, w = fmt_paired(pd, dg) if m not in SET_METRICS else ("set metric: no paired CI", "-")
                ratio = (cell["mean"] / cl["mean"] if lower and m not in SET_METRICS and is_number(cl) and cl["mean"] > 0
                         else None)
                rows.append([horizon_label(h), f"{label} {'↓' if lower else '↑'}", fmt(cell, dg), fmt(cl, dg)] +
                            ([fmt(orc, dg)] if with_oracle else []) + [d, w, "-" if ratio is None else f"{ratio:.2f}"])
                numeric.append([horizon_label(h), label, _mean(cell), _mean(cl)] + ([_mean(orc)] if with_oracle else []) +
                               [None if pd is None else pd.get("diff"), None if pd is None else pd.get("ci_low"),
                                None if pd is None else pd.get("ci_high"), None if pd is None else pd.get("win_rate"),
                                ratio])
    notes = [refs["copy_last"].get("note", "copy-last: the last context frame for every horizon")]
    if with_oracle:
        notes.append(refs["oracle"].get("note", "oracle"))
    notes += [PAIRED_NOTE.replace("first-named side", "model"), f"{sec.get('n_cases', '?')} cases x "
              f"{len((run.get('config') or {}).get('seeds') or []) or '?'} seeds (copy-last and oracle are deterministic)."]
    notes += _metric_notes(set(present))
    if flagged:
        notes.append(FID_NOTE)
    if "flow_epe" in present:
        notes.append("Flow EPE: mean end-point error (px) of OpenCV Farneback flow last real frame -> prediction "
                     "against the exact flow from true depth and the commanded pose, over pixels with valid exact "
                     "flow; the oracle row is the estimator's floor.")
    t = Table(f"{run.get('name', 'model')} vs copy-last ({protocol} protocol)", header, rows, numeric, notes)
    # CSV: spell the CI columns out.
    t.csv_header = header[:-3] + ["diff", "ci_low", "ci_high", "win_rate", "ratio"]
    return t


def met3r_table(runs: list[dict], protocol: str = "rollout") -> Table:
    skips = [h for h in horizons_of(runs, protocol, "met3r") if float(h) in (1.0, 2.0, 4.0)] or \
        horizons_of(runs, protocol, "met3r")
    header = ["Method"] + [f"Skip {horizon_label(h)}" for h in skips]
    rows, numeric = [], []
    for r in runs:
        cells = [(((r.get("protocols") or {}).get(protocol) or {}).get("met3r") or {}).get(str(h)) for h in skips]
        rows.append([r.get("name", "")] + [fmt(c) for c in cells])
        numeric.append([r.get("name", "")] + [_mean(c) for c in cells])
    notes = _collect_unavailable(runs, ["met3r"])
    return Table("Table 3: MEt3R (lower is better)", header, rows, numeric, notes)


def planning_table(runs: list[dict]) -> Table:
    header = ["Method"] + [f"{METRICS[m][0]} ↓" for m in PLANNING] + \
        [f"{label} (mean / median)" for label, _ in PLANNING_COST.values()]
    csv_header = ["Method"] + [METRICS[m][0] for m in PLANNING] + \
        [f"{name}_{stat}" for name in PLANNING_COST for stat in ("mean", "median")]
    rows, numeric = [], []
    for r in runs:
        p = (r.get("protocols") or {}).get("planning") or {}
        spent = p.get("planning_cost") or {}
        rows.append([r.get("name", "")] + [fmt(p.get(m), _digits(m)) for m in PLANNING] +
                    [fmt_mean_median(spent.get(name), d) for name, (_, d) in PLANNING_COST.items()])
        numeric.append([r.get("name", "")] + [_mean(p.get(m)) for m in PLANNING] +
                       [(spent.get(name) or {}).get(stat) for name in PLANNING_COST for stat in ("mean", "median")])
    notes = _collect_unavailable(runs, PLANNING)
    for r in runs:
        p = (r.get("protocols") or {}).get("planning") or {}
        if "unavailable" in p:
            notes.append(f"{r.get('name')}: planning unavailable: {p['unavailable']}")
    notes.append(PLANNING_COST_NOTE)
    t = Table("Table 4: Planning", header, rows, numeric, notes)
    t.csv_header = csv_header
    return t


def inference_ablation_table(runs: list[dict], protocol: str = "rollout") -> Table:
    """Table 5: rows = runs (AR, anchor), columns = horizon x (LPIPS, FID, SE)."""
    hs = sorted(set(horizons_of(runs, protocol, "perceptual")) | set(horizons_of(runs, protocol, "geometric")), key=float)
    cols = [("perceptual", "lpips"), ("perceptual", "fid"), ("geometric", "se")]
    header = ["Inference"] + [f"{horizon_label(h)} {METRICS[m][0]} ↓" for h in hs for _, m in cols]
    rows, numeric = [], []
    for r in runs:
        cells = [metric_cell(r, protocol, s, h, m) for h in hs for s, m in cols]
        rows.append([r.get("name", "")] + [fmt(c, 3 if m == "lpips" else 2) for c, (_, m) in zip(cells, cols * len(hs))])
        numeric.append([r.get("name", "")] + [_mean(c) for c in cells])
    notes = _collect_unavailable(runs, ["lpips", "fid", "se"])
    return Table("Table 5: Inference ablation (same model: AR vs anchor-guided)", header, rows, numeric, notes)


def component_ablation_table(variants: list[dict], se_horizon=None) -> Table:
    """Table 6. `variants`: [{"future": bool, "mask": bool, "chunk": bool,
    "by_interval": {chunk_frames: results}, "default_interval": chunk_frames}, ...].
    SE is read at `se_horizon` (default: the first horizon) for each interval; Avg. LPIPS / FID
    average the default interval's values over every horizon."""
    intervals = sorted({int(k) for v in variants for k in v["by_interval"]}, reverse=True)
    header = ["Future Anchor", "Epi. Mask", "Chunk"] + [f"SE Int.={i} ↓" for i in intervals] + \
        ["SE Avg. ↓", "Avg. LPIPS ↓", "Avg. FID ↓"]
    rows, numeric = [], []
    mark = lambda b: "✓" if b else "×"  # noqa: E731
    for v in variants:
        ses = []
        for i in intervals:
            res = v["by_interval"].get(str(i)) or v["by_interval"].get(i)
            if res is None:
                ses.append(None)
                continue
            hs = horizons_of([res], "rollout", "geometric")
            h = se_horizon if se_horizon is not None else (hs[0] if hs else None)
            ses.append(metric_cell(res, "rollout", "geometric", h, "se") if h is not None else None)
        default = v["by_interval"].get(str(v["default_interval"])) or v["by_interval"].get(v["default_interval"])
        avgs = []
        for m in ("lpips", "fid"):
            vals = [metric_cell(default, "rollout", "perceptual", h, m) for h in horizons_of([default], "rollout", "perceptual")]
            nums = [x["mean"] for x in vals if is_number(x)]
            na = any(isinstance(x, dict) and "unavailable" in x for x in vals)
            avgs.append("n/a" if na and not nums else (f"{np.mean(nums):.3f}" if nums else "-"))
        se_means = [s["mean"] for s in ses if is_number(s)]
        se_avg = f"{np.mean(se_means):.2f}" if se_means else "-"
        rows.append([mark(v["future"]), mark(v["mask"]), mark(v["chunk"])] + [fmt(s, 2) for s in ses] + [se_avg] + avgs)
        numeric.append([int(v["future"]), int(v["mask"]), int(v["chunk"])] + [_mean(s) for s in ses] +
                       [float(se_avg) if se_avg != "-" else None] + [float(a) if a not in ("-", "n/a") else None for a in avgs])
    notes = ["Int. = frames generated between consecutive anchors (chunk length; anchor interval - 1)."]
    return Table("Table 6: Component ablation of AC-DiT", header, rows, numeric, notes)
