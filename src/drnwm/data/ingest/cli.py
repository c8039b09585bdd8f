"""`drnwm data import recon|rosbag`, `drnwm data split`, `drnwm data make-index`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm.data.index import default_index_path, make_index, protocol_problems, write_index
from drnwm.data.ingest.split import make_split
from drnwm.data.partition import DEFAULT_VAL_FRACTION
from drnwm.errors import ConfigError, DataError


OVERWRITE_CAMERA_HELP = "Replace an existing OUT_DIR/camera.json with other settings (refused otherwise)."


def register(app: typer.Typer) -> None:
    import_app = typer.Typer(no_args_is_help=True, help="Import raw RECON HDF5 files or ROS1 bags into the GNM format.")
    app.add_typer(import_app, name="import")

    @import_app.command("recon")
    def import_recon_cmd(
        raw_dir: list[Path] = typer.Argument(..., help="RECON .hdf5 files or folders of them (recursive)."),
        out_dir: Path = typer.Argument(..., help="Output dataset folder."),
        workers: int = typer.Option(1, "--workers", "-j", help="Parallel processes."),
        size: str = typer.Option("320x240", help="Output image WIDTHxHEIGHT (centre-cropped to its aspect)."),
        min_frames: int = typer.Option(8, help="Skip files with fewer frames."),
        overwrite_camera: bool = typer.Option(False, "--overwrite-camera", help=OVERWRITE_CAMERA_HELP),
    ) -> None:
        """RECON HDF5 files -> one trajectory per file. Resumable; unreadable files are skipped."""
        # lazy (both import commands): the importers load h5py or rosbags, which no other command needs
        from drnwm.data.ingest.common import format_summary, parse_size
        from drnwm.data.ingest.recon import import_recon

        summary = import_recon(raw_dir, out_dir, parse_size(size), workers, min_frames,
                               overwrite_camera=overwrite_camera)
        typer.echo(format_summary(summary))

    @import_app.command("rosbag")
    def import_rosbag_cmd(
        paths: list[Path] = typer.Argument(..., help="BAG... OUT_DIR: bag files or folders (recursive), then the output folder."),
        dataset: str = typer.Option(..., "--dataset", "-d", help="scand | tartan_drive | sacson | custom"),
        odom_topic: Optional[list[str]] = typer.Option(None, "--odom-topic", help="Odometry topic(s), first with messages wins."),
        image_topic: Optional[list[str]] = typer.Option(None, "--image-topic", help="Image topic(s) (CompressedImage or Image)."),
        yaw_offset: Optional[float] = typer.Option(None, help="Added to the odometry yaw (rad); preset's by default."),
        crop: Optional[bool] = typer.Option(None, "--crop/--no-crop", help="Centre-crop to the output aspect (preset's by default)."),
        spacing: Optional[float] = typer.Option(None, help="metric_waypoint_spacing (m, > 0) written to camera.json (custom)."),
        workers: int = typer.Option(1, "--workers", "-j", help="Parallel processes."),
        size: str = typer.Option("320x240", help="Output image WIDTHxHEIGHT."),
        min_frames: int = typer.Option(8, help="Drop pieces with fewer frames."),
        max_gap: float = typer.Option(1.0, help="Cut where the latest image or odometry is older than this (s; > 0, at most 60)."),
        overwrite_camera: bool = typer.Option(False, "--overwrite-camera", help=OVERWRITE_CAMERA_HELP),
    ) -> None:
        """ROS1 bags -> 4 Hz trajectories cut at backward motion. Resumable; bad bags are skipped."""
        from drnwm.data.ingest.common import format_summary, parse_size
        from drnwm.data.ingest.rosbag import import_rosbags

        if len(paths) < 2:
            raise ConfigError("give at least one bag (or folder) and the output folder: BAG... OUT_DIR")
        *bags, out_dir = paths
        summary = import_rosbags(bags, out_dir, dataset, odom_topic, image_topic, yaw_offset, crop, spacing,
                                 parse_size(size), workers, min_frames, max_gap=max_gap,
                                 overwrite_camera=overwrite_camera)
        typer.echo(format_summary(summary))

    @app.command("split")
    def split_cmd(
        root: Path = typer.Argument(..., help="Dataset folder."),
        test_fraction: float = typer.Option(0.2, help="Fraction of trajectories in the test split."),
        val_fraction: float = typer.Option(DEFAULT_VAL_FRACTION,
                                           help="Fraction in the validation split (taken after the test split)."),
        seed: int = typer.Option(0, help="Shuffle seed."),
    ) -> None:
        """Write DIR/splits/{train,val,test}/traj_names.txt."""
        s = make_split(root, test_fraction, seed, val_fraction)
        typer.echo(f"{len(s['train'])} train / {len(s['val'])} val / {len(s['test'])} test trajectories "
                   f"-> {root / 'splits'}")

    @app.command("make-index")
    def make_index_cmd(
        root: Path = typer.Argument(..., help="Dataset folder (with splits/)."),
        protocol: str = typer.Option(..., help="time | rollout | navigation"),
        n: Optional[int] = typer.Option(None, help="Cases (default 500 / 150 / 100 as NWM)."),
        seed: int = typer.Option(0, help="Sampling seed."),
        split: str = typer.Option("test", help="Split whose trajectories are used."),
        out: Optional[Path] = typer.Option(None, help="Output file (default DIR/splits/<split>/<protocol file>)."),
    ) -> None:
        """Write an NWM-format test index (list of (trajectory, time, min_offset, max_offset))."""
        cases = make_index(root, protocol, n, seed, split)
        problems = protocol_problems(root, cases, protocol, split=split)
        if problems:  # cannot happen unless the data changed underneath; never write a bad index
            raise DataError(f"generated index is invalid: {problems[0]}")
        path = out or default_index_path(root, protocol, split)
        write_index(path, cases)
        typer.echo(f"{len(cases)} {protocol} cases -> {path}")
