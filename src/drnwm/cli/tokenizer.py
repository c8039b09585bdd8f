"""`drnwm tokenizer train`: the small autoencoder tokenizer of a dataset; `drnwm tokenizer
finetune-decoder`: a sharper decoder for the same latents."""

from __future__ import annotations

from pathlib import Path

import typer

from drnwm.tokenizers.train import train_autoencoder


def register(app: typer.Typer) -> None:
    tokenizer = typer.Typer(no_args_is_help=True, help="Tokenizers: train the small autoencoder of a dataset.")
    app.add_typer(tokenizer, name="tokenizer")

    @tokenizer.command("train")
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

    @tokenizer.command("finetune-decoder")
    def finetune_decoder_cmd(
        tokenizer: Path = typer.Option(..., "--tokenizer", help="autoencoder tokenizer folder whose decoder to fine-tune"),
        data: Path = typer.Option(..., "--data", help="GNM dataset folder with train and test splits"),
        out: Path = typer.Option(..., "--out", help="new tokenizer folder (resumes when it holds finetune_state.pt)"),
        steps: int = typer.Option(1500, "--steps", help="optimiser steps"),
        batch_size: int = typer.Option(32, "--batch-size", help="frames per step"),
        lr: float = typer.Option(2e-4, "--lr", help="peak learning rate of decoder and discriminator (cosine to 10%)"),
        adv_weight: float = typer.Option(0.5, "--adv-weight", help="weight of the adaptive PatchGAN term (0: L1 + MSE only)"),
        disc_start: int = typer.Option(200, "--disc-start", help="step from which the adversarial term is on"),
        disc_width: int = typer.Option(32, "--disc-width", help="channels of the discriminator's first layer"),
        latent_noise: float = typer.Option(0.0, "--latent-noise", help="std of Gaussian noise on the scaled latents"),
        seed: int = typer.Option(0, "--seed", help="seed of the discriminator and the batches"),
        threads: int = typer.Option(0, "--threads", help="torch threads (0: torch's default)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
    ) -> None:
        """Fine-tune only the decoder (encoder and latents unchanged, so every model trained on the
        source's latents still applies); prints its held-out PSNR."""
        from drnwm.tokenizers.decoder_finetune import finetune_decoder

        finetune_decoder(tokenizer, data, out, steps=steps, batch_size=batch_size, lr=lr, adv_weight=adv_weight,
                         disc_start=disc_start, disc_width=disc_width, latent_noise=latent_noise, seed=seed, threads=threads,
                         progress=progress, log=typer.echo)
