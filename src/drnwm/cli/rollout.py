"""`drnwm rollout`: one rollout case from a dataset, with a checkpoint, the oracle or copy-last."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm.data.gnm import GNMDataset
from drnwm.cli.options import WorldModelOptions, world_model_options
from drnwm.errors import ConfigError, DataError
from drnwm.rollout import factory as F
from drnwm.rollout.cases import load_cases
from drnwm.rollout.inference_masks import mask_gating
from drnwm.rollout.outputs import check_rollout_folder, write_rollout
from drnwm.rollout.rollout import build_schedule, rollout_batch
from drnwm.rollout.schedule import parse_horizon


def register(app: typer.Typer) -> None:
    @app.command("rollout")
    @world_model_options
    def rollout_cmd(
        world_model: WorldModelOptions,
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        case: int = typer.Option(0, "--case", help=F.CASE_HELP + " (the rollout index)"),
        horizon: str = typer.Option("16s", "--horizon", help="frames (64) or seconds (16s)"),
        mode: str = typer.Option(F.DEFAULT_MODE, "--mode", help=F.MODE_HELP),
        chunk_context: str = typer.Option("rolling", "--chunk-context", help=F.CHUNK_CONTEXT_HELP),
        step: int = typer.Option(1, "--step", help="ar: frames per step (1 = 4 fps, 4 = NWM's 1 fps eval)"),
        interval: int = typer.Option(4, "--interval", help="anchor: frames between anchors"),
        spacing_override: Optional[float] = typer.Option(None, "--spacing-override", help=F.SPACING_HELP),
        seed: int = typer.Option(0, "--seed", help=F.SEED_HELP),
        split: str = typer.Option("test", "--split", help=F.SPLIT_HELP),
        schedule_out: Optional[Path] = typer.Option(None, "--schedule-out", help="also write the schedule here"),
    ) -> None:
        """Roll a world model out on one case; writes frames, a GIF, a labelled strip PNG and the schedule."""
        world_model.spec()  # a world model is named before anything else is checked
        F.check_mode(mode)
        if mode == "anchor" and step != 1:
            raise ConfigError(f"--step {step} is the AR rollout's frames per model call; --mode anchor places its "
                              "anchors every --interval frames instead")
        check_rollout_folder(out)  # before any work: refuse a folder holding anything but an earlier rollout
        ds = GNMDataset(data)
        n_frames = parse_horizon(horizon, ds.config.fps)
        wm = world_model.load(ds, spacing_override=spacing_override)
        n_ctx = F.context_frames(wm, ds)  # the model's own context size (oracle / copy-last: the dataset's)
        (c,) = load_cases(ds, n_frames, [case], num_context=n_ctx, split=split)
        bad = c.nonfinite_motion(getattr(wm, "spacing", None) or ds.config.metric_waypoint_spacing)
        if bad:  # finite poses so far apart that the model's float32 action is inf: black frames
            raise DataError(f"case {case} ({c.traj!r} at frame {c.time}): the commanded motion to its frame(s) "
                            f"{[c.time + i for i in bad[:8]]} overflows a model's float32 action; check the poses "
                            "(`drnwm data check`)")
        sched = build_schedule(mode, n_frames, n_ctx, step=step, interval=interval,
                               chunk_context=chunk_context)
        (res,) = rollout_batch(wm, [c], sched, seed=seed, progress=True)
        summary = write_rollout(res, out, ds.config.fps, schedule_out,
                                extra={"notes": list(wm.notes), "mask_gating": mask_gating(wm)})
        for note in wm.notes:
            typer.echo(f"note: {note}")
        typer.echo(f"{summary['frames']} frames in {summary['calls']} model calls ({summary['wall_s']:.2f} s) -> {out}")
