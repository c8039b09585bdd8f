"""The folder of a `drnwm plan` run: its files, its manifest (the settings, the weights and each
planned case's data fingerprint, which `--append` and `drnwm plan-compare` check) and its plot."""

from __future__ import annotations

import io
from pathlib import Path

from drnwm.errors import ConfigError
from drnwm.planning.compare import load_plan_run, manifest_cases
from drnwm.data.fingerprint import cases_fingerprint
from drnwm.utils.outputs import OutputFolder
from drnwm.utils.provenance import code_version

# the files each command writes into its --out (the folder holds nothing else: utils/outputs.py)
PLAN_FILES = (r"case_\d{4,}\.json", r"summary\.json", r"trajectories\.png")
COMPARE_FILES = (r"table4_planning\.md", r"table4_planning\.json")


def plot_plans(rows: list[dict]) -> bytes:
    # lazy: matplotlib takes ~0.5 s to import, and its backend must be set before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.2), squeeze=False)
    for ax, r in zip(axes[0], rows):
        for key, style, label in (("true", "k-", "true"), ("planned", "r.-", "planned"), ("random", "c--", "random")):
            xy = r["trajectories"][key]
            ax.plot([p[0] for p in xy], [p[1] for p in xy], style, label=label, ms=3)
        ax.plot(*r["trajectories"]["true"][0][:2], "go", ms=5)
        ax.set_title(f"case {r['case']}: FDE {r['planned']['fde_m']:.2f} m", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0][0].legend(fontsize=7)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def case_entry(data, case: int, traj: str, time: int, horizon: int, num_context: int) -> dict:
    """A planned case as the manifest lists it, with the fingerprint of the frames and poses it reads."""
    return {"case": int(case), "traj": str(traj), "time": int(time),
            "data_sha256": cases_fingerprint(data, [(traj, time)], horizon, num_context)}


def _flat(d: dict) -> dict:
    """{"preset": {"seed": 0}} -> {"preset.seed": 0} (one level: the settings' nesting)."""
    return {f"{k}.{j}" if isinstance(v, dict) else k: w for k, v in d.items()
            for j, w in (v.items() if isinstance(v, dict) else [(None, v)])}


def open_plan_folder(out: Path, append: bool, settings: dict, planned: list[dict], data, horizon: int,
                      num_context: int) -> tuple[OutputFolder, list[dict]]:
    """The plan folder of this run, and the rows of the earlier run it keeps (`--append`). Without
    --append an earlier run's files are removed (a re-run with fewer cases keeps no stale case);
    with it the earlier run must have the same settings, its cases' data must be unchanged, and a
    case number must name the same case in both."""
    extra = {"data": str(data), "code": code_version()}  # provenance, not compared
    if not append:
        return OutputFolder.claim(out, "plan", PLAN_FILES, {**settings, **extra, "cases": planned}), []
    if not out.is_dir():
        raise ConfigError(f"--append: {out} is not the folder of an earlier `drnwm plan` run")
    files, manifest = OutputFolder.resume(out, "plan", PLAN_FILES)
    old = _flat({k: v for k, v in manifest["config"].items() if k not in extra and k != "cases"})
    now = _flat(settings)
    diff = sorted(k for k in set(now) | set(old) if old.get(k) != now.get(k))
    if diff:
        raise ConfigError(f"--append: {out} was planned with other {', '.join(diff)}; plan into another --out")
    old_rows, _ = load_plan_run(out)
    by_id = {e["case"]: e for e in manifest_cases(manifest, out).values()}
    for e in planned:
        o = by_id.get(e["case"])
        if o is not None and (o["traj"], o["time"]) != (e["traj"], e["time"]):
            raise ConfigError(f"--append: case {e['case']} is {e['traj']} t={e['time']} now but was "
                              f"{o['traj']} t={o['time']} in {out} (the index changed); re-plan without --append")
    new_ids = {e["case"] for e in planned}
    kept = [e for i, e in sorted(by_id.items()) if i not in new_ids]
    for e in kept:
        if cases_fingerprint(data, [(e["traj"], e["time"])], horizon, num_context) != e["data_sha256"]:
            raise ConfigError(f"--append: the data of case {e['case']} ({e['traj']} t={e['time']}) changed since "
                              f"{out} was planned; re-plan every case without --append")
    files.config = {**settings, **extra, "cases": kept + planned}
    files.begin()
    kept_keys = {(e["traj"], e["time"]) for e in kept}
    return files, [r for k, r in old_rows.items() if k in kept_keys]
