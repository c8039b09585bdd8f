"""`drnwm tokenizer train`: the small autoencoder tokenizer of a dataset; `drnwm tokenizer
finetune-decoder`: a sharper decoder for the same latents.

Each command's options are the parameters of its library function (`train_autoencoder`,
`finetune_decoder`) that `_SHARED_HELP` or the command give a help text, in the function's order
and with its defaults."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import typer

from drnwm.cli.options import config_options
from drnwm.tokenizers.decoder_finetune import finetune_decoder
from drnwm.tokenizers.train import train_autoencoder

# help of the options both commands take
_SHARED_HELP = {
    "data": "GNM dataset folder with train and test splits",
    "steps": "optimiser steps",
    "batch_size": "frames per step",
    "threads": "torch threads (0: torch's default)",
    "progress": "show a progress bar",
}


def _options(func, **helps: str) -> type:
    """A dataclass for `config_options`: one field per parameter of `func` that `_SHARED_HELP` or
    `helps` (name -> help) name, with func's default and its type (a parameter without a default:
    a required path). The flag is the name with dashes (`--batch-size`), `--x/--no-x` for a bool."""
    declared = {**_SHARED_HELP, **helps}
    fields = []
    for p in inspect.signature(func).parameters.values():
        if p.name not in declared:
            continue
        flag = "--" + p.name.replace("_", "-")
        if isinstance(p.default, bool):
            flag = f"{flag}/--no-{flag[2:]}"
        metadata = {"flag": flag, "help": declared.pop(p.name)}
        if p.default is inspect.Parameter.empty:
            fields.append((p.name, Path, dataclasses.field(metadata=metadata)))
        else:
            fields.append((p.name, type(p.default), dataclasses.field(default=p.default, metadata=metadata)))
    if declared:
        raise TypeError(f"{func.__name__} has no parameters {sorted(declared)}")
    return dataclasses.make_dataclass(f"{func.__name__}_options", fields, frozen=True)


TrainOptions = _options(train_autoencoder,
                        out="tokenizer folder to write (resumes when it holds train_state.pt)",
                        lr="peak learning rate (cosine decay to 10%)",
                        latent_channels="channels of the latent",
                        seed="seed of the initialisation and the batches")
FinetuneOptions = _options(finetune_decoder,
                           tokenizer="autoencoder tokenizer folder whose decoder to fine-tune",
                           out="new tokenizer folder (resumes when it holds finetune_state.pt)",
                           lr="peak learning rate of decoder and discriminator (cosine to 10%)",
                           adv_weight="weight of the adaptive PatchGAN term (0: L1 + MSE only)",
                           disc_start="step from which the adversarial term is on",
                           disc_width="channels of the discriminator's first layer",
                           latent_noise="std of Gaussian noise on the scaled latents",
                           seed="seed of the discriminator and the batches")


def register(app: typer.Typer) -> None:
    tokenizer = typer.Typer(no_args_is_help=True, help="Tokenizers: train the small autoencoder of a dataset.")
    app.add_typer(tokenizer, name="tokenizer")

    @tokenizer.command("train")
    @config_options(TrainOptions, "options")
    def train(options: dict) -> None:
        """Train the autoencoder tokenizer on DATA's train split; prints its held-out PSNR."""
        train_autoencoder(**options, log=typer.echo)

    @tokenizer.command("finetune-decoder")
    @config_options(FinetuneOptions, "options")
    def finetune_decoder_cmd(options: dict) -> None:
        """Fine-tune only the decoder (encoder and latents unchanged, so every model trained on the
        source's latents still applies); prints its held-out PSNR."""
        finetune_decoder(**options, log=typer.echo)
