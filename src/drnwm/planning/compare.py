"""Table 4 from saved `drnwm plan` runs: paired differences over the cases they share.

Each run folder holds one `case_NNNN.json` per planned case (`drnwm plan` writes them as it goes).
Cases are matched by (trajectory, time); every run must have planned the same cases, else the
comparison is refused (a mean over other cases is not a paired difference). For ATE / FDE / RPE
(metres, lower is better) each run gets its mean, and every run after the first its paired
difference to the first with the bootstrap 95 % CI over cases and the win rate
(`drnwm.eval.stats.paired_difference`). The random-action baseline of the first run is a
reference row.
"""

from __future__ import annotations

import json
from pathlib import Path

from drnwm.errors import DataError
from drnwm.eval.report import fmt_paired
from drnwm.eval.stats import paired_difference
from drnwm.planning.evaluate import summarize

METRICS = (("ate_m", "ATE (m)"), ("fde_m", "FDE (m)"), ("rpe_m", "RPE (m)"))


def load_plan_rows(folder: str | Path) -> dict[tuple[str, int], dict]:
    """{(traj, time): row} of a `drnwm plan` output folder."""
    folder = Path(folder)
    files = sorted(folder.glob("case_*.json"))
    if not files:
        raise DataError(f"{folder}: no case_*.json (run `drnwm plan --out {folder}` first)")
    rows = {}
    for f in files:
        try:
            r = json.loads(f.read_text())
            rows[(str(r["traj"]), int(r["time"]))] = r
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise DataError(f"{f}: not a drnwm plan case file ({e})") from e
    return rows


def compare_plans(folders: list[str | Path], names: list[str] | None = None, n_resamples: int = 2000) -> dict:
    """-> {"names", "n_cases", "rows": [{"name", metric: mean, "paired": {metric: P}}], "random": {...},
    "markdown"}; the first folder is the baseline."""
    runs = [load_plan_rows(f) for f in folders]
    names = names or [Path(f).name for f in folders]
    keys = sorted(runs[0])
    for f, r in zip(folders[1:], runs[1:]):
        if sorted(r) != keys:
            raise DataError(f"{f}: planned other cases than {folders[0]} ({len(r)} vs {len(keys)}); "
                            "plan the same cases (same --data, --cases/--case) to compare")
    rows_of = [[run[k] for k in keys] for run in runs]
    means = [summarize(rows) for rows in rows_of]  # the means `drnwm plan` writes to summary.json

    def values(rows, which, m):
        return [r[which][m] for r in rows]

    def delta(p):  # the eval tables' formatter (no CI under MIN_CI_CASES cases), without their star
        return "Δ " + fmt_paired(p, 3)[0].rstrip("*")

    out_rows = []
    for i, (name, rows) in enumerate(zip(names, rows_of)):
        row = {"name": name, "paired": {}}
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
             "| method | " + " | ".join(label for _, label in METRICS) + " |",
             "|---|" + "---|" * len(METRICS)]
    for row in out_rows:
        cells = [f"{row[m]:.3f}" + (f" ({delta(p)}, win {100 * p['win_rate']:.0f}%)" if (p := row["paired"].get(m)) else "")
                 for m, _ in METRICS]
        lines.append(f"| {row['name']} | " + " | ".join(cells) + " |")
    lines.append(f"| random actions (prior; Δ vs {names[0]}) | "
                 + " | ".join(f"{random[m]:.3f} ({delta(rnd_paired[m])})" for m, _ in METRICS) + " |")
    return {"names": names, "n_cases": len(keys), "cases": [list(k) for k in keys], "rows": out_rows,
            "random": random, "random_paired": rnd_paired, "markdown": "\n".join(lines) + "\n"}
