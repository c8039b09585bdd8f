"""`drnwm data encode`: pre-encode a dataset's frames into a latent cache. Registered in the `data`
group (cli._REGISTRY); it lives here because it builds a tokenizer, and the tokenizers import data."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm import tokenizers
from drnwm.data.gnm import GNMDataset
from drnwm.data.latent_cache import check_encode_options, encode_dataset
from drnwm.errors import ConfigError


def register(app: typer.Typer) -> None:
    @app.command("encode")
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
