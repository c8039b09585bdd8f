"""`drnwm plan`: CEM planning or ranking of proposed trajectories on test cases."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from drnwm.errors import ConfigError
from drnwm.rollout.cli import COMPILE_HELP, FAST_HELP


def _parse_cases(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def plot_plans(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drnwm.utils.io import atomic_write_bytes
    import io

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
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="save_pretrained folder"),
        oracle: bool = typer.Option(False, "--oracle", help="render ground truth (synthetic world)"),
        cases: str = typer.Option("0-4", "--cases", help="case numbers: '0-4' or '0,3,7'"),
        planner: str = typer.Option("cem", "--planner", help="cem | rank"),
        preset: str = typer.Option("paper", "--preset", help="paper (32 samples, 4 s) | nwm (120, top-5, 2 s)"),
        iterations: Optional[int] = typer.Option(None, "--iterations", help="CEM iterations (default preset's)"),
        cost: str = typer.Option("lpips", "--cost", help="lpips | dreamsim | pixel | latent"),
        lpips_backbone: Optional[str] = typer.Option(None, "--lpips-backbone", help="AlexNet backbone file"),
        candidates: Optional[Path] = typer.Option(None, "--candidates",
                                                  help="rank: JSON {case: [[[x, y, yaw], ...], ...]} in the start frame"),
        rollout_mode: str = typer.Option("final", "--rollout", help="final | ar | anchor (how candidates roll out)"),
        sampler: str = typer.Option("ddim", "--sampler"),
        steps: int = typer.Option(50, "--steps"),
        seed: int = typer.Option(0, "--seed"),
        device: str = typer.Option("cpu", "--device"),
        split: str = typer.Option("test", "--split"),
        fast: bool = typer.Option(False, "--fast", help=FAST_HELP),
        compile: bool = typer.Option(False, "--compile", help=COMPILE_HELP),
    ) -> None:
        """Plan towards each case's goal image (the true frame at the horizon) and score the plans."""
        import dataclasses

        import torch

        from drnwm.data.gnm import GNMDataset
        from drnwm.geometry.se2 import se2_compose
        from drnwm.planning.cem import PRESETS, cem_plan, get_prior, random_plan, rank_trajectories
        from drnwm.planning.costs import make_cost
        from drnwm.planning.metrics import trajectory_metrics
        from drnwm.rollout.cases import load_cases
        from drnwm.rollout.cli import build_world_model
        from drnwm.utils.io import atomic_write_json

        if planner not in ("cem", "rank"):
            raise ConfigError("--planner must be cem or rank")
        if preset not in PRESETS:
            raise ConfigError(f"--preset must be one of {sorted(PRESETS)}")
        cfg = dataclasses.replace(PRESETS[preset], seed=seed, rollout=rollout_mode)
        if iterations:
            cfg = dataclasses.replace(cfg, iterations=iterations)
        ds = GNMDataset(data)
        spacing = ds.config.metric_waypoint_spacing
        wm = build_world_model(checkpoint, oracle, data, sampler=sampler, steps=steps, device=device, dataset=ds,
                               fast=fast, compile=compile)
        cost_fn = make_cost(cost, lpips_backbone=lpips_backbone, tokenizer=getattr(wm, "tokenizer", None), device=device)
        prior = get_prior(ds.config.name, ds)
        props = json.loads(candidates.read_text()) if candidates else {}
        rows = []
        out.mkdir(parents=True, exist_ok=True)
        for case in load_cases(ds, cfg.horizon, _parse_cases(cases), ds.config.context_size, split,
                               index="navigation_eval"):
            goal = case.gt_frames[-1]
            if planner == "cem":
                res = cem_plan(wm, case, goal, cost_fn, prior, spacing, cfg, progress=True)
            else:
                start = case.context_poses[-1]
                if str(case.case_id) in props:
                    rel = torch.tensor(props[str(case.case_id)], dtype=torch.float64)
                    cand = se2_compose(start.expand_as(rel), rel)
                else:  # no proposals given: samples from the prior stand in for NoMaD's
                    cand = torch.stack([random_plan(case, prior, spacing, cfg, seed=seed * 1000 + s)
                                        for s in range(cfg.num_samples)])
                res = rank_trajectories(wm, case, cand, goal, cost_fn, rollout_mode, seed)
            rnd = random_plan(case, prior, spacing, cfg, seed=seed + 12345 + case.case_id)
            row = {"case": case.case_id, "traj": case.traj, "time": case.time, "cost": res.cost,
                   "planned": trajectory_metrics(res.poses, case.future_poses, spacing),
                   "random": trajectory_metrics(rnd, case.future_poses, spacing),
                   "history": res.history,
                   "trajectories": {"true": [case.context_poses[-1].tolist()] + case.future_poses.tolist(),
                                    "planned": [case.context_poses[-1].tolist()] + res.poses.tolist(),
                                    "random": [case.context_poses[-1].tolist()] + rnd.tolist()}}
            atomic_write_json(out / f"case_{case.case_id:04d}.json", row)
            rows.append(row)
        keys = rows[0]["planned"].keys()
        summary = {"planner": planner, "preset": dataclasses.asdict(cfg), "cost": cost, "prior": dataclasses.asdict(prior),
                   "cases": len(rows), "notes": list(wm.notes),
                   "planned": {k: sum(r["planned"][k] for r in rows) / len(rows) for k in keys},
                   "random": {k: sum(r["random"][k] for r in rows) / len(rows) for k in keys}}
        atomic_write_json(out / "summary.json", summary)
        plot_plans(out / "trajectories.png", rows[:8])
        typer.echo(f"planned: ATE {summary['planned']['ate_m']:.3f} m, FDE {summary['planned']['fde_m']:.3f} m | "
                   f"random: ATE {summary['random']['ate_m']:.3f} m, FDE {summary['random']['fde_m']:.3f} m -> {out}")
