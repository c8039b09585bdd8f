"""Table 4 from saved `drnwm plan` runs: paired differences over the cases they share.

Each run folder holds one `case_NNNN.json` per planned case (`drnwm plan` writes them as it goes)
and a `manifest.json` listing the files of that run (`drnwm.utils.outputs`): only those are read,
and only from a run that finished. Cases are matched by (trajectory, time); every run must have
planned the same cases to the same horizon on the same data (the content fingerprint of the frames
and poses each case read, in the manifest), else the comparison is refused (a mean over other cases, or
over a dataset regenerated in between, is not a paired difference). A case file without a metric,
or with a non-finite one, is refused too: dropping it would flatter the run that failed there.
For ATE / FDE / RPE (metres, lower is better) each run gets its mean, and every run after the
first its paired difference to the first with the bootstrap 95 % CI over cases and the win rate
(`drnwm.metrics.stats.paired_difference`). The random-action baseline of the first run is a
reference row. Each run also shows what planning cost per case (world-model calls, frames predicted,
wall time: mean / median, `drnwm.planning.evaluate.PLANNING_COST`); "-" for runs planned before
these were recorded.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from drnwm.errors import DataError
from drnwm.metrics.stats import fmt_mean_median, fmt_paired, paired_difference
from drnwm.planning.evaluate import PLANNING_COST, PLANNING_COST_NOTE, cost_summary
from drnwm.utils.outputs import read_listed_json, read_manifest

METRICS = (("ate_m", "ATE (m)"), ("fde_m", "FDE (m)"), ("rpe_m", "RPE (m)"))
CASE_FILE = re.compile(r"case_\d{4,}\.json")


def _check_row(r, where: str) -> tuple[str, int]:
    """A case row's (traj, time), once its metrics are checked (DataError naming the file otherwise)."""
    if not isinstance(r, dict) or not isinstance(r.get("traj"), str) or not isinstance(r.get("time"), int) \
            or isinstance(r.get("time"), bool):
        raise DataError(f"{where}: not a drnwm plan case file (traj / time)")
    key = (r["traj"], r["time"])
    for which in ("planned", "random"):
        for m, _ in METRICS:
            v = r.get(which, {}).get(m) if isinstance(r.get(which), dict) else None
            if v is None or isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DataError(f"{where}: no {which}.{m} (a number); not a complete drnwm plan case file")
            if not math.isfinite(v):
                raise DataError(f"{where}: {which}.{m} is {v}; a case without a finite error cannot be "
                                "compared (re-plan it)")
    return key


def manifest_cases(manifest: dict, folder) -> dict[tuple[str, int], dict]:
    """{(traj, time): {"case", "traj", "time", "data_sha256"}} of a plan manifest's cases."""
    entries = manifest["config"].get("cases")
    ok = isinstance(entries, list) and all(
        isinstance(e, dict) and isinstance(e.get("traj"), str) and isinstance(e.get("data_sha256"), str)
        and all(isinstance(e.get(k), int) and not isinstance(e.get(k), bool) for k in ("case", "time"))
        for e in entries)
    if not ok:
        raise DataError(f"{folder}: malformed manifest (config.cases)")
    return {(e["traj"], e["time"]): e for e in entries}


def load_plan_run(folder: str | Path) -> tuple[dict[tuple[str, int], dict], dict]:
    """({(traj, time): row}, manifest) of a finished `drnwm plan` output folder: the case files its
    manifest lists, nothing else that may lie in the folder."""
    folder = Path(folder)
    manifest = read_manifest(folder, "plan")
    planned = manifest_cases(manifest, folder)
    names = [f for f in manifest["files"] if CASE_FILE.fullmatch(f)]
    if not names:
        raise DataError(f"{folder}: its manifest lists no case_*.json (run `drnwm plan --out {folder}` first)")
    rows: dict[tuple[str, int], dict] = {}
    for name in names:
        r = read_listed_json(folder, name)
        key = _check_row(r, str(folder / name))
        if key in rows:
            raise DataError(f"{folder / name}: a second file for case {key}")
        if key not in planned:
            raise DataError(f"{folder / name}: case {key} is not one its manifest says was planned")
        rows[key] = r
    return rows, manifest


def load_plan_rows(folder: str | Path) -> dict[tuple[str, int], dict]:
    """{(traj, time): row} of a `drnwm plan` output folder (`load_plan_run`)."""
    return load_plan_run(folder)[0]


def compare_plans(folders: list[str | Path], names: list[str] | None = None, n_resamples: int = 2000) -> dict:
    """-> {"names", "n_cases", "rows": [{"name", metric: mean, "paired": {metric: P}, "planning_cost":
    `cost_summary`}], "random": {...}, "markdown"}; the first folder is the baseline."""
    loaded = [load_plan_run(f) for f in folders]
    runs = [rows for rows, _ in loaded]
    cfgs = [m["config"] for _, m in loaded]
    data = [manifest_cases(m, f) for (_, m), f in zip(loaded, folders)]
    names = names or [Path(f).name for f in folders]
    keys = sorted(runs[0])
    for f, r, c, d in zip(folders[1:], runs[1:], cfgs[1:], data[1:]):
        if sorted(r) != keys:
            raise DataError(f"{f}: planned other cases than {folders[0]} ({len(r)} vs {len(keys)}); "
                            "plan the same cases (same --data, --cases/--case) to compare")
        h0, h = ((x["preset"] if isinstance(x.get("preset"), dict) else {}).get("horizon") for x in (cfgs[0], c))
        if h != h0:
            raise DataError(f"{f}: planned to a horizon of {h} frames, {folders[0]} to {h0}; "
                            "plan both to one --horizon")
        for k in keys:
            if d[k]["data_sha256"] != data[0][k]["data_sha256"]:
                raise DataError(f"{f}: planned on other data than {folders[0]} (case {k[0]} t={k[1]}: data "
                                f"fingerprint {d[k]['data_sha256']} vs {data[0][k]['data_sha256']}; its frames or "
                                "poses differ, e.g. the dataset was regenerated in between); re-plan both on one "
                                "copy of the data")
    rows_of = [[run[k] for k in keys] for run in runs]
    # the means `drnwm plan` writes to summary.json, of the metrics checked above
    means = [{w: {m: sum(r[w][m] for r in rows) / len(rows) for m, _ in METRICS} for w in ("planned", "random")}
             for rows in rows_of]

    def values(rows, which, m):
        return [r[which][m] for r in rows]

    def delta(p):  # the eval tables' formatter (no CI under MIN_CI_CASES cases), without their star
        return "Δ " + fmt_paired(p, 3)[0].rstrip("*")

    out_rows = []
    for i, (name, rows) in enumerate(zip(names, rows_of)):
        row = {"name": name, "paired": {}, "planning_cost": cost_summary(rows)}
        for m, _ in METRICS:
            row[m] = means[i]["planned"][m]
            if i:
                row["paired"][m] = paired_difference(values(rows, "planned", m), values(rows_of[0], "planned", m),
                                                     True, n_resamples=n_resamples)
        out_rows.append(row)
    random = {m: means[0]["random"][m] for m, _ in METRICS}
    rnd_paired = {m: paired_difference(values(rows_of[0], "random", m), values(rows_of[0], "planned", m), True,
                                       n_resamples=n_resamples) for m, _ in METRICS}
    lines = [f"Table 4 (planning), {len(keys)} cases; Δ = row − {names[0]}, paired bootstrap 95% CI over cases, "
             "win = share of cases where the row is better (lower).", "",
             "| method | " + " | ".join(label for _, label in METRICS) + " | "
             + " | ".join(f"{label} (mean / median)" for label, _ in PLANNING_COST.values()) + " |",
             "|---|" + "---|" * (len(METRICS) + len(PLANNING_COST))]
    for row in out_rows:
        cells = [f"{row[m]:.3f}" + (f" ({delta(p)}, win {100 * p['win_rate']:.0f}%)" if (p := row["paired"].get(m)) else "")
                 for m, _ in METRICS]
        cells += [fmt_mean_median(row["planning_cost"][name], d) for name, (_, d) in PLANNING_COST.items()]
        lines.append(f"| {row['name']} | " + " | ".join(cells) + " |")
    lines.append(f"| random actions (prior; Δ vs {names[0]}) | "
                 + " | ".join(f"{random[m]:.3f} ({delta(rnd_paired[m])})" for m, _ in METRICS)
                 + " | -" * len(PLANNING_COST) + " |")
    lines += ["", PLANNING_COST_NOTE]
    return {"names": names, "n_cases": len(keys), "cases": [list(k) for k in keys], "rows": out_rows,
            "random": random, "random_paired": rnd_paired, "markdown": "\n".join(lines) + "\n"}
