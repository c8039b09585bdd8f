"""`drnwm ablate --checkpoint ACDIT --data DIR --out DIR`: the paper's Tables 5 and 6."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm.eval.ablate import run_ablation
from drnwm.eval.cli import parse_list
from drnwm.rollout import factory as F


def register(app: typer.Typer) -> None:
    @app.command("ablate")
    def ablate_cmd(
        checkpoint: str = typer.Option(..., "--checkpoint", help="AC-DiT checkpoint folder (or oracle / copy-last, to check the pipeline)"),
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        tables: str = typer.Option("5,6", "--tables", help="which tables: 5, 6 or 5,6"),
        cases: Optional[int] = typer.Option(None, "--cases", help=F.CASES_HELP),
        seeds: str = typer.Option("0,1,2", "--seeds", help="sampling seeds, e.g. 0,1,2"),
        steps: int = typer.Option(50, "--steps", help=F.STEPS_HELP),
        sampler: str = typer.Option("ddim", "--sampler", help=F.SAMPLER_HELP),
        horizons: str = typer.Option("1,2,4,8,16", "--horizons", help="seconds"),
        intervals: str = typer.Option("4,3,2", "--intervals", help="anchor intervals in frames (Int. = I - 1)"),
        ar_steps: str = typer.Option("1,4", "--ar-steps",
                                     help="Table 5's AR rows: frames between targets (1 = 4 fps, 4 = 1 fps at 4 Hz)"),
        lpips_backbone: Optional[str] = typer.Option(None, "--lpips-backbone", help="AlexNet weights file (else $DRNWM_LPIPS_BACKBONE)"),
        vae_path: Optional[Path] = typer.Option(None, "--vae-path", help=F.VAE_HELP),
        device: str = typer.Option("cpu", "--device", help=F.DEVICE_HELP),
    ) -> None:
        """Table 5 (AR vs anchor inference, same model) and Table 6 (future / mask / chunk on-off)."""
        res = run_ablation(checkpoint, str(data), out, tables=tuple(parse_list(tables, str)), cases=cases,
                           seeds=parse_list(seeds, int), steps=steps, sampler=sampler,
                           horizons=parse_list(horizons), intervals=tuple(parse_list(intervals, int)),
                           default_interval=parse_list(intervals, int)[0], lpips_backbone=lpips_backbone,
                           device=device, vae_path=None if vae_path is None else str(vae_path),
                           ar_steps=tuple(parse_list(ar_steps, int)))
        for t in res["tables"]:
            typer.echo(t.markdown())
        typer.echo(f"report: {res['report']}")
