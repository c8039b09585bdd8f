"""`drnwm world generate` and `drnwm world show`: the synthetic 3-D world (`drnwm.synthetic`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import typer
from PIL import Image

from drnwm.data.partition import DEFAULT_VAL_FRACTION
from drnwm.errors import DataError, OutputError
from drnwm.synthetic.dataset import generate_dataset
from drnwm.utils.io import atomic_open


def _check_out_folder(out: Path) -> None:
    """OutputError when `out`, or the nearest existing folder above it, is not a folder (a file in
    the way): said before any rendering, in one line."""
    for p in (out, *out.parents):
        if os.path.lexists(p):
            if not p.is_dir():
                what = "is" if p == out else f"is under {p}, which is"
                raise OutputError(f"--out {out} {what} a file, not a folder; choose another --out")
            return


def register(app: typer.Typer) -> None:
    world = typer.Typer(no_args_is_help=True, help="Synthetic 3-D world: generate datasets with exact geometry.")
    app.add_typer(world, name="world")

    @world.command()
    def generate(
        out: Path = typer.Option(..., "--out", help="output folder (GNM layout)"),
        trajectories: int = typer.Option(40, "--trajectories", help="number of trajectories"),
        frames: int = typer.Option(80, "--frames", help="frames per trajectory (4 Hz)"),
        size: int = typer.Option(64, "--size", help="square image size in pixels"),
        seed: int = typer.Option(0, "--seed", help="seed of the trajectories (and of the world unless --world-seed)"),
        test_fraction: float = typer.Option(0.2, "--test-fraction", help="share of trajectories in the test split"),
        val_fraction: float = typer.Option(DEFAULT_VAL_FRACTION, "--val-fraction",
                                           help="share of trajectories in the validation split (every choice and "
                                                "in-training probe reads it; taken after the test split)"),
        world_seed: int = typer.Option(None, "--world-seed", help="seed of the scene (default: --seed)"),
        profile: str = typer.Option("classic", "--profile",
                                    help="motion profile: classic (stops, turns in place) or arcs (smooth driving)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    ) -> None:
        """Render a synthetic-world dataset: <traj>/{i}.jpg, traj_data.pkl, camera.json, world.json, splits."""
        _check_out_folder(out)
        try:
            s = generate_dataset(out, trajectories, frames, size, seed, test_fraction=test_fraction,
                                 val_fraction=val_fraction, world_seed=world_seed, progress=progress, profile=profile)
        except (FileExistsError, NotADirectoryError, IsADirectoryError) as e:  # something in the way inside --out
            raise OutputError(f"cannot write under --out {out}: {e.filename or ''}: {e.strerror or e}") from None
        typer.echo(f"wrote {s['out']}: {s['trajectories']} trajectories ({s['train']} train / {s['val']} val / {s['test']} test), "
                   f"{s['frames']} frames of {size}x{size}, {s['metres']:.1f} m driven, {s['seconds']:.1f} s")

    @world.command()
    def show(
        data: Path = typer.Option(..., "--data", help="a generated dataset folder"),
        traj: str = typer.Option(..., "--traj", help="trajectory name, e.g. traj_0000"),
        out: Path = typer.Option(..., "--out", help="PNG to write"),
        every: int = typer.Option(4, "--every", help="show every n-th frame"),
        cols: int = typer.Option(8, "--cols", help="frames per row"),
    ) -> None:
        """Write a contact sheet of one trajectory's frames (every n-th frame, row-major)."""
        folder = data / traj
        if not folder.is_dir():
            raise DataError(f"{folder}: no such trajectory")
        files = sorted((p for p in folder.glob("*.jpg") if p.stem.isdigit()), key=lambda p: int(p.stem))[::max(1, every)]
        if not files:
            raise DataError(f"{folder}: no frames")
        imgs = [np.asarray(Image.open(p).convert("RGB")) for p in files]
        h, w = imgs[0].shape[:2]
        rows = (len(imgs) + cols - 1) // cols
        sheet = np.zeros((rows * h, min(cols, len(imgs)) * w, 3), np.uint8)
        for k, im in enumerate(imgs):
            r, c = divmod(k, cols)
            sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = im[:h, :w]
        with atomic_open(out, "wb") as f:
            Image.fromarray(sheet).save(f, format="PNG")
        typer.echo(f"wrote {out}: {len(imgs)} frames of {traj}")
