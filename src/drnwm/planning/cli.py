"""`drnwm plan`: CEM planning or ranking of proposed trajectories on test cases."""

from __future__ import annotations

import dataclasses
import io
import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from drnwm.data.fingerprint import content_fingerprint
from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError
from drnwm.planning.cem import PRESETS, get_prior
from drnwm.planning.compare import compare_plans
from drnwm.planning.costs import make_cost
from drnwm.planning.evaluate import PLANNERS, evaluate_planning, summarize
from drnwm.rollout import factory as F
from drnwm.rollout.cases import load_cases
from drnwm.rollout.schedule import parse_horizon
from drnwm.utils.outputs import OutputFolder, cases_fingerprint
from drnwm.utils.provenance import code_version

DEFAULT_CASES = 5  # cases planned when neither --case nor --cases is given
# the files each command writes into its --out (the folder holds nothing else: utils/outputs.py)
PLAN_FILES = (r"case_\d{4,}\.json", r"summary\.json", r"trajectories\.png")
COMPARE_FILES = (r"table4_planning\.md", r"table4_planning\.json")


def select_cases(case: list[int] | None, cases: str | None) -> list[int] | int | None:
    """The cases a command names: `--case N` (repeatable) = those case numbers; `--cases N` = how
    many (the first N). The old `--cases 0-4` / `--cases 0,3,7` list of case numbers still works,
    with a deprecation note. -> a list of case numbers, a count, or None (the default count)."""
    if case and cases is not None:
        raise ConfigError("give --case N (case numbers) or --cases N (how many), not both")
    if case:
        return list(case)
    if cases is None:
        return None
    text = cases.strip()
    if "-" in text or "," in text:
        out: list[int] = []
        try:
            for part in text.split(","):
                part = part.strip()
                if "-" in part:
                    a, b = part.split("-")
                    out += list(range(int(a), int(b) + 1))
                elif part:
                    out.append(int(part))
        except ValueError:
            raise ConfigError(f"--cases {cases!r}: expected how many cases (a number)") from None
        print(f"note: --cases {text} (a list of case numbers) is deprecated: --cases is how many cases; "
              f"name case numbers with --case N (repeatable)", file=sys.stderr)
        return out
    try:
        n = int(text)
    except ValueError:
        raise ConfigError(f"--cases {cases!r}: expected how many cases (a number)") from None
    if n < 1:
        raise ConfigError(f"--cases is how many cases (>= 1), got {n}; for case number {n} use --case {n}")
    return n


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


def _case_entry(data, case: int, traj: str, time: int, horizon: int, num_context: int) -> dict:
    """A planned case as the manifest lists it, with the fingerprint of the frames and poses it reads."""
    return {"case": int(case), "traj": str(traj), "time": int(time),
            "data_sha256": cases_fingerprint(data, [(traj, time)], horizon, num_context)}


def _flat(d: dict) -> dict:
    """{"preset": {"seed": 0}} -> {"preset.seed": 0} (one level: the settings' nesting)."""
    return {f"{k}.{j}" if isinstance(v, dict) else k: w for k, v in d.items()
            for j, w in (v.items() if isinstance(v, dict) else [(None, v)])}


def _open_plan_folder(out: Path, append: bool, settings: dict, planned: list[dict], data, horizon: int,
                      num_context: int) -> tuple[OutputFolder, list[dict]]:
    """The plan folder of this run, and the rows of the earlier run it keeps (`--append`). Without
    --append an earlier run's files are removed (a re-run with fewer cases keeps no stale case);
    with it the earlier run must have the same settings, its cases' data must be unchanged, and a
    case number must name the same case in both."""
    extra = {"data": str(data), "code": code_version()}  # provenance, not compared
    if not append:
        return OutputFolder.claim(out, "plan", PLAN_FILES, {**settings, **extra, "cases": planned}), []
    from drnwm.planning.compare import load_plan_run, manifest_cases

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


def register(app: typer.Typer) -> None:
    @app.command("plan")
    def plan_cmd(
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=F.CHECKPOINT_HELP),
        oracle: bool = typer.Option(False, "--oracle", help=F.ORACLE_HELP, hidden=True),
        case: Optional[List[int]] = typer.Option(None, "--case", help=F.CASE_HELP + " (navigation index); repeatable"),
        cases: Optional[str] = typer.Option(None, "--cases", help="how many cases: the first N of the navigation "
                                            f"index (default {DEFAULT_CASES})"),
        planner: str = typer.Option("cem", "--planner", help="cem | rank"),
        preset: str = typer.Option("paper", "--preset", help="paper (32 samples, 4 s) | nwm (120, top-5, 2 s)"),
        iterations: Optional[int] = typer.Option(None, "--iterations", help="CEM iterations (default preset's)"),
        horizon: Optional[str] = typer.Option(None, "--horizon",
                                              help="planning horizon, frames (8) or seconds (2s); the goal is the true "
                                                   "frame there (default preset's: paper 4 s, nwm 2 s)"),
        cost: str = typer.Option("lpips", "--cost", help="lpips | dreamsim | pixel | latent"),
        lpips_backbone: Optional[str] = typer.Option(None, "--lpips-backbone", help="AlexNet backbone file"),
        candidates: Optional[Path] = typer.Option(None, "--candidates",
                                                  help="rank: JSON {case: [[[x, y, yaw], ...], ...]} in the start frame"),
        mode: str = typer.Option(F.DEFAULT_MODE, "--mode", help="how candidates roll out before scoring: " + F.MODE_HELP
                                 + " | final (one jump to the last frame: fastest)"),
        rollout_mode: Optional[str] = typer.Option(None, "--rollout", hidden=True, help="deprecated spelling of --mode"),
        step: int = typer.Option(1, "--step", help="AR candidate rollouts: frames between calls (1 = NWM's 4 fps, "
                                                    "4 = its 1 fps at 4 Hz data)"),
        vae_path: Optional[Path] = typer.Option(None, "--vae-path", help=F.VAE_HELP),
        sampler: str = typer.Option("ddim", "--sampler", help=F.SAMPLER_HELP),
        steps: int = typer.Option(50, "--steps", help=F.STEPS_HELP),
        seed: int = typer.Option(0, "--seed", help="planning seed (CEM samples, noise, the random baseline)"),
        device: str = typer.Option("cpu", "--device", help=F.DEVICE_HELP),
        split: str = typer.Option("test", "--split", help=F.SPLIT_HELP),
        fast: bool = typer.Option(False, "--fast", help=F.FAST_HELP),
        compile: bool = typer.Option(False, "--compile", help=F.COMPILE_HELP),
        append: bool = typer.Option(False, "--append",
                                    help="add these cases to the finished `drnwm plan` run in --out (same settings, "
                                         "its cases' data unchanged) instead of replacing that run"),
    ) -> None:
        """Plan towards each case's goal image (the true frame at the horizon) and score the plans."""
        spec = F.world_model_spec(checkpoint, oracle)
        if rollout_mode is not None:
            print("note: --rollout is deprecated; use --mode", file=sys.stderr)
            mode = rollout_mode
        F.check_mode(mode, extra=("final",))
        if planner not in PLANNERS:
            raise ConfigError("--planner must be cem or rank")
        if preset not in PRESETS:
            raise ConfigError(f"--preset must be one of {sorted(PRESETS)}")
        chosen = select_cases(case, cases)
        if step < 1:
            raise ConfigError(f"--step must be >= 1 frame, got {step}")
        cfg = dataclasses.replace(PRESETS[preset], seed=seed, rollout=mode, ar_step=step)
        if iterations is not None:
            if iterations < 1:
                raise ConfigError(f"--iterations must be >= 1 CEM iteration, got {iterations}")
            cfg = dataclasses.replace(cfg, iterations=iterations)
        ds = GNMDataset(data)
        if horizon is not None:
            frames = parse_horizon(horizon, ds.config.fps)
            if frames % cfg.num_segments:
                raise ConfigError(f"--horizon {horizon} = {frames} frames is not a multiple of the preset's "
                                  f"{cfg.num_segments} action segments")
            cfg = dataclasses.replace(cfg, horizon=frames)
        spacing = ds.config.metric_waypoint_spacing
        wm = F.load_world_model(spec, ds, sampler=sampler, steps=steps, device=device, fast=fast, compile=compile,
                                vae_path=vae_path)
        cost_fn = make_cost(cost, lpips_backbone=lpips_backbone, tokenizer=getattr(wm, "tokenizer", None), device=device)
        prior = get_prior(ds.config.name, ds)
        props = json.loads(candidates.read_text()) if candidates else {}
        n_ctx = F.context_frames(wm, ds)  # the model's own context size (oracle / copy-last: the dataset's)
        selected = load_cases(ds, cfg.horizon, chosen if isinstance(chosen, list) else None, n_ctx,
                              split, index="navigation_eval",
                              limit=None if isinstance(chosen, list) else (chosen or DEFAULT_CASES))
        # what the plans depend on, for `plan-compare` and `--append`: the settings, the weights and
        # each case's data (a content fingerprint: a dataset regenerated in place keeps its path);
        # the folder is claimed only now, so a run refused above leaves an earlier run's folder as it was
        settings = {"checkpoint": spec, "checkpoint_weights_sha256": content_fingerprint(spec, skip_docs=True),
                    "split": split, "planner": planner, "preset": dataclasses.asdict(cfg), "cost": cost,
                    "sampler": sampler, "steps": steps,
                    "candidates_sha256": content_fingerprint(candidates) if candidates else None}
        planned = [_case_entry(data, c.case_id, c.traj, c.time, cfg.horizon, n_ctx) for c in selected]
        files, kept = _open_plan_folder(out, append, settings, planned, data, cfg.horizon, n_ctx)
        rows = evaluate_planning(wm, selected, cost_fn, prior, spacing, cfg, planner=planner, proposals=props,
                                 progress=True, desc=f"plan ({planner})",
                                 on_row=lambda r: files.write_json(f"case_{r['case']:04d}.json", r))
        rows = sorted(kept + rows, key=lambda r: r["case"])
        means = summarize(rows)
        summary = {"planner": planner, "preset": dataclasses.asdict(cfg), "cost": cost, "prior": dataclasses.asdict(prior),
                   "cases": len(rows), "notes": list(wm.notes), **means}
        files.write_json("summary.json", summary)
        files.write_bytes("trajectories.png", plot_plans(rows[:8]))
        files.finish()
        typer.echo(f"planned: ATE {summary['planned']['ate_m']:.3f} m, FDE {summary['planned']['fde_m']:.3f} m | "
                   f"random: ATE {summary['random']['ate_m']:.3f} m, FDE {summary['random']['fde_m']:.3f} m -> {out}")

    @app.command("plan-compare")
    def plan_compare_cmd(
        runs: List[Path] = typer.Argument(..., help="`drnwm plan` output folders; the first is the baseline"),
        out: Path = typer.Option(..., "--out", help="folder for table4_planning.md / .json"),
        names: Optional[str] = typer.Option(None, "--names", help="comma-separated row names (default: folder names)"),
    ) -> None:
        """Table 4 from saved plans: means and paired 95% CIs over the cases the runs share."""
        res = compare_plans(runs, F.parse_names(names, len(runs)))
        files = OutputFolder.claim(out, "plan-compare", COMPARE_FILES,
                                   {"runs": [str(r) for r in runs], "names": res["names"], "code": code_version()})
        files.write_bytes("table4_planning.md", res["markdown"].encode())
        files.write_json("table4_planning.json", {k: v for k, v in res.items() if k != "markdown"})
        files.finish()
        typer.echo(res["markdown"] + f"-> {out}")
