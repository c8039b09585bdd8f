"""Paper-style reports from saved results: Markdown + CSV tables, horizon plots, strips, HTML.

Tables follow the paper's layouts:
- Table 1 (perceptual drift): rows horizon x metric (LPIPS, DreamSim, FID, + PSNR, SSIM), one
  column per method, and a Gain (%) column (last method vs the first) when two or more are compared.
- Table 2 (geometric drift): rows horizon x (ED, SE, GT-RE), same columns.
- Table 3 (MEt3R): rows = methods, columns = skips 1 s / 2 s / 4 s.
- Table 4 (planning): rows = methods, columns = ATE, FDE, RPE, LPIPS.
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
(`drnwm.eval.stats`, computed from the per-case values in results.json).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drnwm.eval.results import METRICS, is_number
from drnwm.eval.stats import MIN_CI_CASES, ci_excludes_zero, paired_difference
from drnwm.utils.io import atomic_write_bytes, atomic_write_text

PERCEPTUAL = ["lpips", "dreamsim", "incep_pool", "incep_mixed", "fid", "kid", "psnr", "ssim"]
GEOMETRIC = ["ed", "se", "gt_reproj", "flow_epe"]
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


def _finite_or_zero(x) -> float:
    return float(x) if x is not None and math.isfinite(x) else 0.0


STD_NOTE = "Cells are mean ± the sample standard deviation (ddof = 1) over sampling seeds."


def _digits(metric: str) -> int:
    return {"fid": 2, "psnr": 2, "se": 2, "ed": 2, "gt_reproj": 2, "flow_epe": 2, "ate": 2, "fde": 2, "rpe": 3,
            "kid": 4, "incep_pool": 4, "incep_mixed": 4}.get(metric, 3)


def fmt_paired(pd: dict | None, digits: int = 3) -> tuple[str, str]:
    """("diff [lo, hi]" with a * when the CI excludes 0, "win% (wins/n)") of a paired_difference."""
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


def _get(run, protocol, section, horizon, metric):
    return (((run.get("protocols") or {}).get(protocol) or {}).get(section) or {}).get(str(horizon), {}).get(metric)


def _horizons(runs, protocol, section) -> list:
    hs = set()
    for r in runs:
        hs |= set(((r.get("protocols") or {}).get(protocol) or {}).get(section, {}) or {})
    return sorted(hs, key=float)


def _hlabel(h) -> str:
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
    present = [m for m in metrics if any(_get(r, protocol, section, h, m) is not None
                                         for r in runs for h in _horizons(runs, protocol, section))]
    for h in _horizons(runs, protocol, section):
        for m in present:
            label, lower = METRICS[m]
            arrow = "↓" if lower else "↑"
            cells = [_get(r, protocol, section, h, m) for r in runs]
            row = [_hlabel(h), f"{label} {arrow}"] + [fmt(c, _digits(m)) for c in cells]
            nrow = [_hlabel(h), label] + [_mean(c) for c in cells]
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
                rows.append([_hlabel(h), f"{label} {'↓' if lower else '↑'}", fmt(cell, dg), fmt(cl, dg)] +
                            ([fmt(orc, dg)] if with_oracle else []) + [d, w, "-" if ratio is None else f"{ratio:.2f}"])
                numeric.append([_hlabel(h), label, _mean(cell), _mean(cl)] + ([_mean(orc)] if with_oracle else []) +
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
    skips = [h for h in _horizons(runs, protocol, "met3r") if float(h) in (1.0, 2.0, 4.0)] or \
        _horizons(runs, protocol, "met3r")
    header = ["Method"] + [f"Skip {_hlabel(h)}" for h in skips]
    rows, numeric = [], []
    for r in runs:
        cells = [(((r.get("protocols") or {}).get(protocol) or {}).get("met3r") or {}).get(str(h)) for h in skips]
        rows.append([r.get("name", "")] + [fmt(c) for c in cells])
        numeric.append([r.get("name", "")] + [_mean(c) for c in cells])
    notes = _collect_unavailable(runs, ["met3r"])
    return Table("Table 3: MEt3R (lower is better)", header, rows, numeric, notes)


def planning_table(runs: list[dict]) -> Table:
    header = ["Method"] + [f"{METRICS[m][0]} ↓" for m in PLANNING]
    rows, numeric = [], []
    for r in runs:
        p = (r.get("protocols") or {}).get("planning") or {}
        rows.append([r.get("name", "")] + [fmt(p.get(m), _digits(m)) for m in PLANNING])
        numeric.append([r.get("name", "")] + [_mean(p.get(m)) for m in PLANNING])
    notes = _collect_unavailable(runs, PLANNING)
    for r in runs:
        p = (r.get("protocols") or {}).get("planning") or {}
        if "unavailable" in p:
            notes.append(f"{r.get('name')}: planning unavailable: {p['unavailable']}")
    return Table("Table 4: Planning", header, rows, numeric, notes)


def inference_ablation_table(runs: list[dict], protocol: str = "rollout") -> Table:
    """Table 5: rows = runs (AR, anchor), columns = horizon x (LPIPS, FID, SE)."""
    hs = sorted(set(_horizons(runs, protocol, "perceptual")) | set(_horizons(runs, protocol, "geometric")), key=float)
    cols = [("perceptual", "lpips"), ("perceptual", "fid"), ("geometric", "se")]
    header = ["Inference"] + [f"{_hlabel(h)} {METRICS[m][0]} ↓" for h in hs for _, m in cols]
    rows, numeric = [], []
    for r in runs:
        cells = [_get(r, protocol, s, h, m) for h in hs for s, m in cols]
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
            hs = _horizons([res], "rollout", "geometric")
            h = se_horizon if se_horizon is not None else (hs[0] if hs else None)
            ses.append(_get(res, "rollout", "geometric", h, "se") if h is not None else None)
        default = v["by_interval"].get(str(v["default_interval"])) or v["by_interval"].get(v["default_interval"])
        avgs = []
        for m in ("lpips", "fid"):
            vals = [_get(default, "rollout", "perceptual", h, m) for h in _horizons([default], "rollout", "perceptual")]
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


# --------------------------------------------------------------------------- plots and strips


def plot_metric(runs: list[dict], protocol: str, section: str, metric: str, path: str | os.PathLike) -> bool:
    """One metric against horizon, one line per run (error bars = sample std over seeds). False if no data."""
    # lazy: matplotlib takes ~0.5 s to import, and its backend must be set before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 3.2), dpi=110)
    any_line = False
    for r in runs:
        hs = [h for h in _horizons([r], protocol, section) if is_number(_get(r, protocol, section, h, metric))]
        if not hs:
            continue
        ms = [_get(r, protocol, section, h, metric) for h in hs]
        ax.errorbar([float(h) for h in hs], [m["mean"] for m in ms], yerr=[_finite_or_zero(m.get("std")) for m in ms],
                    marker="o", capsize=3, label=r.get("name", ""))
        any_line = True
    if not any_line:
        plt.close(fig)
        return False
    label, lower = METRICS[metric]
    ax.set_xscale("log", base=2)
    ticks = sorted({float(h) for r in runs for h in _horizons([r], protocol, section)})
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(f"{label} ({'lower' if lower else 'higher'} is better)")
    ax.set_title(f"{label} vs horizon ({protocol})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


def load_strips(run: dict) -> dict | None:
    """The run's strips.npz (saved by the runner): obs (C, H, W, 3), gt / pred (C, nh, H, W, 3) uint8."""
    p = run.get("_path")
    if not p:
        return None
    f = Path(p).parent / "strips.npz"
    if not f.is_file():
        return None
    with np.load(f, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def strip_label(name: str, width: int = 18) -> str:
    """A run's name wrapped into lines of at most `width` characters (words longer than that are
    broken): the strip's label column then stays one frame wide, where a long one-line name made
    tight_layout shrink every frame of the strip."""
    return textwrap.fill(name, width=width)


def plot_strip(runs: list[dict], strips: list[dict], case: int, path: str | os.PathLike) -> bool:
    """Qualitative strip for one case: rows = ground truth, then each run; columns = horizons."""
    # lazy: matplotlib takes ~0.5 s to import, and its backend must be set before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    usable = [(r, s) for r, s in zip(runs, strips) if s is not None and s["pred"].shape[0] > case]
    if not usable:
        return False
    ref = usable[0][1]
    hs = list(ref["horizons"])
    nrows, ncols = 1 + len(usable), 1 + len(hs)
    fig, axes = plt.subplots(nrows, ncols, figsize=(1.3 * ncols, 1.4 * nrows), dpi=110, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    axes[0, 0].imshow(ref["obs"][case])
    axes[0, 0].set_title("obs t=0", fontsize=7)
    for j, h in enumerate(hs):
        axes[0, j + 1].imshow(ref["gt"][case, j])
        axes[0, j + 1].set_title(f"{float(h):g}s", fontsize=7)
    axes[0, 1].text(0.03, 0.97, "GT", transform=axes[0, 1].transAxes, ha="left", va="top", fontsize=7,
                    bbox={"facecolor": "white", "alpha": 0.8, "pad": 1, "linewidth": 0})
    for i, (r, s) in enumerate(usable, start=1):
        axes[i, 0].text(0.5, 0.5, strip_label(r.get("name", "")), ha="center", va="center", fontsize=7)
        for j in range(min(len(hs), s["pred"].shape[1])):
            axes[i, j + 1].imshow(s["pred"][case, j])
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


# --------------------------------------------------------------------------- whole report


def _code_label(code: dict | None) -> str:
    """'drnwm 0.1.0, source 1a2b3c4d, git 0f1e2d3 (+ local changes)' or 'not recorded' (older runs)."""
    if not code:
        return "not recorded"
    git = code.get("git")
    at = f", git {git['commit'][:7]}" + (" (+ local changes)" if git.get("dirty") else "") if git else ""
    return f"drnwm {code.get('drnwm')}, source {str(code.get('source_sha256'))[:8]}{at}"


def _run_description(r: dict) -> str:
    """One run's line in a report: its key settings and the code that measured it (a merged run: each
    seed run's code, listed once per distinct version)."""
    cfg = r.get("config", {})
    parts = [f"{k}={cfg[k]}" for k in ("checkpoint", "mode", "protocol", "cases", "seeds", "sampler", "steps") if k in cfg]
    code = r.get("code")
    labels = [_code_label(c) for c in code] if isinstance(code, list) else [_code_label(code)]
    parts.append("code: " + "; ".join(dict.fromkeys(labels)))
    return ", ".join(parts)


def build_report(runs: list[dict], out: str | os.PathLike, title: str = "drnwm evaluation report",
                 extra_tables: list[Table] | None = None, intro: str = "", n_strips: int = 2) -> dict:
    """Write report.md, report.html, tables/*.{md,csv}, plots/*.png, strips/*.png under `out`.

    Returns {"markdown": path, "html": path, "tables": [...], "plots": [...], "strips": [...]}.
    """
    out = Path(out)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(exist_ok=True)
    (out / "strips").mkdir(exist_ok=True)
    tables: list[tuple[str, Table]] = []
    for protocol, tag in (("rollout", "rollout"), ("time", "time")):
        if any(protocol in (r.get("protocols") or {}) for r in runs):
            tables.append((f"table1_{tag}", horizon_table(runs, protocol, "perceptual", PERCEPTUAL,
                                                          f"Table 1: Perceptual drift ({protocol} protocol)")))
            tables.append((f"table2_{tag}", horizon_table(runs, protocol, "geometric", GEOMETRIC,
                                                          f"Table 2: Geometric drift ({protocol} protocol)")))
    for protocol in ("time", "rollout"):
        for i, r in enumerate(runs):
            t = baseline_table(r, protocol)
            if t is not None:
                tables.append((f"vs_copy_last_{protocol}" + (f"_{i + 1}" if len(runs) > 1 else ""), t))
    if any("met3r" in ((r.get("protocols") or {}).get("rollout") or {}) for r in runs):
        tables.append(("table3_met3r", met3r_table(runs)))
    if any("planning" in (r.get("protocols") or {}) for r in runs):
        tables.append(("table4_planning", planning_table(runs)))
    for i, t in enumerate(extra_tables or []):
        tables.append((f"extra{i + 1}", t))
    for name, t in tables:
        atomic_write_text(out / "tables" / f"{name}.md", t.markdown())
        atomic_write_text(out / "tables" / f"{name}.csv", t.csv())

    plots = []
    for protocol in ("rollout", "time"):
        for section, metrics in (("perceptual", PERCEPTUAL), ("geometric", GEOMETRIC)):
            for m in metrics:
                p = out / "plots" / f"{protocol}_{m}.png"
                if plot_metric(runs, protocol, section, m, p):
                    plots.append(p)
    strips_data = [load_strips(r) for r in runs]
    strips = []
    for c in range(n_strips):
        p = out / "strips" / f"case{c}.png"
        if plot_strip(runs, strips_data, c, p):
            strips.append(p)

    md = [f"# {title}", ""]
    if intro:
        md += [intro, ""]
    md += ["## Runs", ""]
    for r in runs:
        md.append(f"- **{r.get('name')}**: " + _run_description(r))
        for n in r.get("notes", []) or []:
            md.append(f"  - {n}")
    md.append("")
    md += ["## Tables", "", STD_NOTE, ""] + [t.markdown() for _, t in tables]
    if plots:
        md += ["## Metrics vs horizon", ""] + [f"![{p.stem}](plots/{p.name})" for p in plots] + [""]
    if strips:
        md += ["## Qualitative strips", "", "Rows: ground truth, then each method; columns: horizons.", ""]
        md += [f"![{p.stem}](strips/{p.name})" for p in strips] + [""]
    atomic_write_text(out / "report.md", "\n".join(md))

    def img(p: Path) -> str:
        data = base64.b64encode(p.read_bytes()).decode()
        return f"<img alt='{html.escape(p.stem)}' src='data:image/png;base64,{data}'/>"

    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
             "margin:8px 0}td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}img{margin:4px;"
             "max-width:100%}.notes{font-size:12px;color:#555}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if intro:
        parts.append(f"<p>{html.escape(intro)}</p>")
    parts.append("<h2>Runs</h2><ul>")
    for r in runs:
        desc = _run_description(r)
        notes = "".join(f"<li>{html.escape(n)}</li>" for n in r.get("notes", []) or [])
        parts.append(f"<li><b>{html.escape(str(r.get('name')))}</b>: {html.escape(desc)}<ul>{notes}</ul></li>")
    parts.append(f"</ul><h2>Tables</h2><p class='notes'>{html.escape(STD_NOTE)}</p>" + "".join(t.html() for _, t in tables))
    if plots:
        parts.append("<h2>Metrics vs horizon</h2>" + "".join(img(p) for p in plots))
    if strips:
        parts.append("<h2>Qualitative strips</h2><p>Rows: ground truth, then each method; columns: horizons.</p>"
                     + "".join(img(p) for p in strips))
    parts.append("</body></html>")
    atomic_write_text(out / "report.html", "\n".join(parts))
    return {"markdown": out / "report.md", "html": out / "report.html", "tables": [n for n, _ in tables],
            "plots": plots, "strips": strips}


def finite_or_none(x):
    return x if isinstance(x, float) and math.isfinite(x) else None
