"""`drnwm plan`: CEM planning or ranking of proposed trajectories on test cases."""

from __future__ import annotations

import dataclasses
import io
import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError
from drnwm.planning.cem import PRESETS, get_prior
from drnwm.planning.compare import compare_plans
from drnwm.planning.costs import make_cost
from drnwm.planning.evaluate import PLANNERS, evaluate_planning, summarize
from drnwm.rollout import factory as F
from drnwm.rollout.cases import load_cases
from drnwm.rollout.schedule import parse_horizon
from drnwm.utils.io import atomic_write_bytes, atomic_write_json

DEFAULT_CASES = 5  # cases planned when neither --case nor --cases is given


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


def plot_plans(path: Path, rows: list[dict]) -> None:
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
    atomic_write_bytes(path, buf.getvalue())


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
        vae_path: Optional[Path] = typer.Option(None, "--vae-path", help=F.VAE_HELP),
        sampler: str = typer.Option("ddim", "--sampler", help=F.SAMPLER_HELP),
        steps: int = typer.Option(50, "--steps", help=F.STEPS_HELP),
        seed: int = typer.Option(0, "--seed", help="planning seed (CEM samples, noise, the random baseline)"),
        device: str = typer.Option("cpu", "--device", help=F.DEVICE_HELP),
        split: str = typer.Option("test", "--split", help=F.SPLIT_HELP),
        fast: bool = typer.Option(False, "--fast", help=F.FAST_HELP),
        compile: bool = typer.Option(False, "--compile", help=F.COMPILE_HELP),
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
        cfg = dataclasses.replace(PRESETS[preset], seed=seed, rollout=mode)
        if iterations:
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
        selected = load_cases(ds, cfg.horizon, chosen if isinstance(chosen, list) else None, ds.config.context_size,
                              split, index="navigation_eval",
                              limit=None if isinstance(chosen, list) else (chosen or DEFAULT_CASES))
        out.mkdir(parents=True, exist_ok=True)
        rows = evaluate_planning(wm, selected, cost_fn, prior, spacing, cfg, planner=planner, proposals=props,
                                 progress=True, desc=f"plan ({planner})",
                                 on_row=lambda r: atomic_write_json(out / f"case_{r['case']:04d}.json", r))
        means = summarize(rows)
        summary = {"planner": planner, "preset": dataclasses.asdict(cfg), "cost": cost, "prior": dataclasses.asdict(prior),
                   "cases": len(rows), "notes": list(wm.notes), **means}
        atomic_write_json(out / "summary.json", summary)
        plot_plans(out / "trajectories.png", rows[:8])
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
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / "table4_planning.md", res["markdown"].encode())
        atomic_write_json(out / "table4_planning.json", {k: v for k, v in res.items() if k != "markdown"})
        typer.echo(res["markdown"] + f"-> {out}")
