"""`drnwm rollout`: one rollout case from a dataset, with a checkpoint or the oracle."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm.errors import ConfigError


def build_world_model(checkpoint: Optional[Path], oracle: bool, data: Path, *, sampler: str = "ddim", steps: int = 50,
                      device: str = "cpu", dataset=None, fast: bool = False, compile: bool = False,
                      spacing_override: float | None = None):
    """The world model a command asked for: exactly one of --checkpoint / --oracle (fast / compile:
    the bf16 inference path of drnwm.inference, for a checkpoint)."""
    if bool(checkpoint) == bool(oracle):
        raise ConfigError("give exactly one of --checkpoint CKPT or --oracle")
    if oracle:
        from drnwm.rollout.oracle import OracleWorldModel

        return OracleWorldModel.from_dir(data, image_size=dataset.image_size if dataset is not None else None)
    from drnwm.rollout.model import ModelWorldModel

    return ModelWorldModel.from_pretrained(
        checkpoint, sampler=sampler, steps=steps, device=device,
        spacing=dataset.config.metric_waypoint_spacing if dataset is not None else None,
        camera=dataset.camera if dataset is not None else None,
        image_size=dataset.image_size if dataset is not None else None,
        fast=fast, compile=compile, spacing_override=spacing_override,
    )


FAST_HELP = "bf16 fast inference path (drnwm.inference; 2-3x faster CDiT-S/2 steps on CPUs with bf16 units)"
COMPILE_HELP = "fast path + torch.compile (first call compiles for ~20-60 s; pays off on long runs)"


def register(app: typer.Typer) -> None:
    @app.command("rollout")
    def rollout_cmd(
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="save_pretrained folder"),
        oracle: bool = typer.Option(False, "--oracle", help="render ground truth (synthetic world)"),
        case: int = typer.Option(0, "--case", help="case number in the test rollout index"),
        horizon: str = typer.Option("16s", "--horizon", help="frames (64) or seconds (16s)"),
        mode: str = typer.Option("anchor", "--mode", help="ar | anchor"),
        chunk_context: str = typer.Option("rolling", "--chunk-context", help="rolling | anchors"),
        step: int = typer.Option(1, "--step", help="ar: frames per step (1 = 4 fps, 4 = NWM's 1 fps eval)"),
        interval: int = typer.Option(4, "--interval", help="anchor: frames between anchors"),
        spacing_override: Optional[float] = typer.Option(
            None, "--spacing-override",
            help="waypoint spacing (m) for the model's actions when the dataset's differs from the one the "
                 "checkpoint was trained with (otherwise that is an error)"),
        sampler: str = typer.Option("ddim", "--sampler", help="ddim | ddpm"),
        steps: int = typer.Option(50, "--steps", help="sampler steps"),
        seed: int = typer.Option(0, "--seed"),
        device: str = typer.Option("cpu", "--device"),
        split: str = typer.Option("test", "--split"),
        schedule_out: Optional[Path] = typer.Option(None, "--schedule-out", help="also write the schedule here"),
        fast: bool = typer.Option(False, "--fast", help=FAST_HELP),
        compile: bool = typer.Option(False, "--compile", help=COMPILE_HELP),
    ) -> None:
        """Roll a world model out on one case; writes frames, a GIF, a strip PNG and the schedule."""
        from drnwm.data.gnm import GNMDataset
        from drnwm.rollout.cases import load_cases
        from drnwm.rollout.outputs import write_rollout
        from drnwm.rollout.rollout import build_schedule, rollout_batch
        from drnwm.rollout.schedule import parse_horizon

        ds = GNMDataset(data)
        n_frames = parse_horizon(horizon, ds.config.fps)
        wm = build_world_model(checkpoint, oracle, data, sampler=sampler, steps=steps, device=device, dataset=ds,
                               fast=fast, compile=compile, spacing_override=spacing_override)
        (c,) = load_cases(ds, n_frames, [case], num_context=ds.config.context_size, split=split)
        sched = build_schedule(mode, n_frames, ds.config.context_size, step=step, interval=interval,
                               chunk_context=chunk_context)
        (res,) = rollout_batch(wm, [c], sched, seed=seed, progress=True)
        summary = write_rollout(res, out, ds.config.fps, schedule_out, extra={"notes": list(wm.notes)})
        for note in wm.notes:
            typer.echo(f"note: {note}")
        typer.echo(f"{summary['frames']} frames in {summary['calls']} model calls ({summary['wall_s']:.2f} s) -> {out}")
