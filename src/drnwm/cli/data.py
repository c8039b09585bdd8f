"""`drnwm data ...`: datasets in the GNM format. `check`, `encode` (a latent cache, through a
tokenizer), `import recon|rosbag`, `split`, `make-index`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from drnwm import tokenizers
from drnwm.data.check import check_dataset
from drnwm.data.gnm import GNMDataset
from drnwm.data.index import default_index_path, make_index, protocol_problems, write_index
from drnwm.data.ingest.split import make_split
from drnwm.data.latent_cache import check_encode_options, encode_dataset
from drnwm.data.partition import DEFAULT_VAL_FRACTION
from drnwm.errors import ConfigError, DataError
from drnwm.utils.text import rich_literal

OVERWRITE_CAMERA_HELP = "Replace an existing OUT_DIR/camera.json with other settings (refused otherwise)."


def register(app: typer.Typer) -> None:
    data = typer.Typer(no_args_is_help=True, help="Datasets in the GNM format: check, encode latents, split, "
                                                  "make-index, import raw recordings.")
    app.add_typer(data, name="data")

    @data.command("check")
    def check(
        root: Path = typer.Argument(..., help="Dataset folder in the GNM format."),
        context: int = typer.Option(4, help="Context frames a sample needs."),
        horizon: int = typer.Option(64, help="Frames ahead a sample needs."),
        splits_dir: Optional[Path] = typer.Option(None, help="NWM split folder <splits>/<dataset> to check too."),
        decode: bool = typer.Option(True, help="Fully decode every JPEG (--no-decode: headers only)."),
        max_step: float = typer.Option(100.0, "--max-step", help="Longest plausible frame-to-frame move (metres)."),
    ) -> None:
        """Validate a dataset and list every problem; exit code 1 when any is found."""
        problems = check_dataset(root, context, horizon, splits_dir, decode=decode, progress=True, max_step=max_step)
        console = Console()
        if not problems:
            console.print(f"[green]{rich_literal(root)}: no problems found[/green]", soft_wrap=True)
            raise typer.Exit(0)
        # paths, trajectory names and messages are the user's text: shown literally (no markup, no escapes)
        table = Table(title=f"{len(problems)} problem(s) in {rich_literal(root)}")
        for col in ("kind", "trajectory", "frame", "detail"):
            table.add_column(col, overflow="fold")
        for p in problems:
            table.add_row(p.kind, rich_literal(p.traj or "-"), "-" if p.frame is None else str(p.frame),
                          rich_literal(p.message))
        console.print(table)
        raise typer.Exit(1)

    @data.command("encode")
    def encode(
        root: Path = typer.Argument(..., help="Dataset folder in the GNM format."),
        tokenizer: str = typer.Option("pixel", help="pixel | sd-vae | autoencoder"),
        vae_path: Optional[Path] = typer.Option(None, help="Local folder of the SD-VAE (sd-vae-ft-ema), or of "
                                                "the autoencoder (`drnwm tokenizer train`)."),
        space_to_depth: int = typer.Option(1, help="Pixel tokenizer: space-to-depth factor."),
        out: Optional[Path] = typer.Option(None, help="Cache folder (default DIR/.drnwm-cache/latents-<key>)."),
        shard_size: int = typer.Option(64, help="Trajectories per shard."),
        batch_size: int = typer.Option(16, help="Frames per encoder call."),
        image_size: Optional[int] = typer.Option(None, help="Override the dataset's image size."),
        dtype: str = typer.Option("float32", help="float32 | float16 | bfloat16"),
        device: str = typer.Option("cpu", help="torch device for the encoder."),
    ) -> None:
        """Pre-encode every frame into sharded safetensors latents (resumable)."""
        check_encode_options(shard_size, batch_size, dtype)  # before loading a tokenizer
        if image_size is not None and image_size < 8:
            raise ConfigError(f"--image-size must be >= 8, got {image_size}")
        if tokenizer == "pixel":
            cfg = {"name": "pixel", "space_to_depth": space_to_depth}
        elif tokenizer == "sd-vae":
            if vae_path is None:
                raise ConfigError("--tokenizer sd-vae needs --vae-path LOCAL_DIR (a diffusers AutoencoderKL folder)")
            cfg = {"name": "sd-vae", "path": str(vae_path)}
        elif tokenizer == "autoencoder":
            if vae_path is None:
                raise ConfigError("--tokenizer autoencoder needs --vae-path DIR (a folder written by `drnwm tokenizer train`)")
            cfg = {"name": "autoencoder", "path": str(vae_path)}
        else:
            raise ConfigError(f"unknown tokenizer {tokenizer!r}; choose pixel, sd-vae or autoencoder")
        tok = tokenizers.build_tokenizer(cfg)
        if hasattr(tok, "to"):
            tok = tok.to(device) or tok
        ds = GNMDataset(root, image_size=image_size)
        path = encode_dataset(root, tok, out, shard_size=shard_size, batch_size=batch_size, dtype=dtype,
                              device=device, dataset=ds)
        typer.echo(f"latents written to {path}")

    import_app = typer.Typer(no_args_is_help=True, help="Import raw RECON HDF5 files or ROS1 bags into the GNM format.")
    data.add_typer(import_app, name="import")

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

    @data.command("split")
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

    @data.command("make-index")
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
