"""`drnwm tokenizer train`: the small autoencoder tokenizer of a dataset."""

from __future__ import annotations

from pathlib import Path

import typer

from drnwm.tokenizers.train import train_autoencoder


def register(app: typer.Typer) -> None:
    @app.command("train")
    def train(
        data: Path = typer.Option(..., "--data", help="GNM dataset folder with train and test splits"),
        out: Path = typer.Option(..., "--out", help="tokenizer folder to write (resumes when it holds train_state.pt)"),
        steps: int = typer.Option(3000, "--steps", help="optimiser steps"),
        batch_size: int = typer.Option(32, "--batch-size", help="frames per step"),
        lr: float = typer.Option(1e-3, "--lr", help="peak learning rate (cosine decay to 10%)"),
        latent_channels: int = typer.Option(8, "--latent-channels", help="channels of the latent"),
        seed: int = typer.Option(0, "--seed", help="seed of the initialisation and the batches"),
        threads: int = typer.Option(0, "--threads", help="torch threads (0: torch's default)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    ) -> None:
        """Train the autoencoder tokenizer on DATA's train split; prints its held-out PSNR."""
        train_autoencoder(data, out, steps=steps, batch_size=batch_size, lr=lr, latent_channels=latent_channels,
                          seed=seed, threads=threads, progress=progress, log=typer.echo)
