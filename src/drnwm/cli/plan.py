"""`drnwm plan`: CEM planning or ranking of proposed trajectories on test cases; `drnwm
plan-compare`: Table 4 from saved plans."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from drnwm.cli.options import WorldModelOptions, removed_option, world_model_options
from drnwm.utils.fingerprint import content_fingerprint
from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError
from drnwm.planning.cem import PRESETS, get_prior
from drnwm.planning.compare import compare_plans
from drnwm.planning.costs import make_cost
from drnwm.planning.evaluate import PLANNERS, evaluate_planning, summarize
from drnwm.planning.runs import COMPARE_FILES, case_entry, open_plan_folder, plot_plans
from drnwm.rollout import factory as F
from drnwm.rollout.cases import load_cases
from drnwm.rollout.schedule import parse_horizon
from drnwm.utils.distributed import concat_blocks, ranks
from drnwm.utils.outputs import OutputFolder
from drnwm.utils.provenance import code_version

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


def register(app: typer.Typer) -> None:
    @app.command("plan")
    @world_model_options
    def plan_cmd(
        world_model: WorldModelOptions,
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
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
        removed_rollout: Optional[str] = removed_option("--rollout", "--mode"),
        step: int = typer.Option(1, "--step", help="AR candidate rollouts: frames between calls (1 = NWM's 4 fps, "
                                                    "4 = its 1 fps at 4 Hz data)"),
        seed: int = typer.Option(0, "--seed", help="planning seed (CEM samples, noise, the random baseline)"),
        split: str = typer.Option("test", "--split", help=F.SPLIT_HELP),
        append: bool = typer.Option(False, "--append",
                                    help="add these cases to the finished `drnwm plan` run in --out (same settings, "
                                         "its cases' data unchanged) instead of replacing that run"),
    ) -> None:
        """Plan towards each case's goal image (the true frame at the horizon) and score the plans."""
        spec = world_model.spec()
        procs = ranks(world_model.device)  # under torchrun each rank plans a block of the cases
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
        wm = world_model.load(ds)
        cost_fn = make_cost(cost, lpips_backbone=lpips_backbone, tokenizer=getattr(wm, "tokenizer", None),
                            device=world_model.device)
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
                    "sampler": world_model.sampler, "steps": world_model.steps,
                    "candidates_sha256": content_fingerprint(candidates) if candidates else None}
        planned = [case_entry(data, c.case_id, c.traj, c.time, cfg.horizon, n_ctx) for c in selected]
        claimed = procs.on_main(lambda: open_plan_folder(out, append, settings, planned, data, cfg.horizon, n_ctx))
        write_row = (lambda r: claimed[0].write_json(f"case_{r['case']:04d}.json", r)) if procs.main else None
        rows = evaluate_planning(wm, selected[procs.shard(len(selected))], cost_fn, prior, spacing, cfg,
                                 planner=planner, proposals=props, progress=procs.main, desc=f"plan ({planner})",
                                 on_row=write_row)
        received = procs.gather(rows)
        if not procs.main:  # rank 0 writes every rank's cases and the summary
            return
        files, kept = claimed
        for block in received[1:]:
            for r in block:
                write_row(r)
        rows = sorted(kept + concat_blocks(received), key=lambda r: r["case"])
        means = summarize(rows)
        summary = {"planner": planner, "preset": dataclasses.asdict(cfg), "cost": cost, "prior": dataclasses.asdict(prior),
                   "cases": len(rows), "notes": list(wm.notes), **means}
        files.write_json("summary.json", summary)
        files.write_bytes("trajectories.png", plot_plans(rows[:8]))
        files.finish()
        spent = summary["planning_cost"]
        typer.echo(f"planned: ATE {summary['planned']['ate_m']:.3f} m, FDE {summary['planned']['fde_m']:.3f} m | "
                   f"random: ATE {summary['random']['ate_m']:.3f} m, FDE {summary['random']['fde_m']:.3f} m | "
                   "per case: "
                   + (f"{spent['wm_calls']['mean']:.1f} world-model calls, {spent['plan_wall_s']['mean']:.2f} s"
                      if spent["wm_calls"] and spent["plan_wall_s"] else "cost not recorded (earlier cases)")
                   + f" -> {out}")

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
