"""`drnwm convert-nwm IN.pth.tar OUT_DIR`: an NWM checkpoint -> a drnwm model folder;
`drnwm convert-nwm --to-nwm MODEL_DIR OUT.pth.tar`: back to NWM's layout (`drnwm.models.nwm_convert`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm.models.cdit import count_parameters
from drnwm.models.nwm_convert import convert_nwm_checkpoint, export_nwm_checkpoint


def register(app: typer.Typer) -> None:
    @app.command("convert-nwm")
    def convert_nwm(
        checkpoint: Path = typer.Argument(..., help="NWM checkpoint, e.g. cdit_xl_100000.pth.tar (with --to-nwm: "
                                                    "the drnwm model folder)"),
        out_dir: Path = typer.Argument(..., help="output folder (model.safetensors + config.json + README.md); with "
                                                 "--to-nwm: the .pth.tar to write"),
        which: str = typer.Option("ema", help="'ema' (inference weights) or 'model'"),
        arch: Optional[str] = typer.Option(None, help="size preset (CDiT-XL/2, ...); default: the config the file "
                                                      "records, else its shapes' preset"),
        num_heads: Optional[int] = typer.Option(None, "--num-heads",
                                                help="attention heads, for a checkpoint that records none and "
                                                     "matches no preset (no weight's shape holds the head count)"),
        max_params: Optional[float] = typer.Option(None, help="refuse a model with more parameters than this "
                                                   "(default 4e9 or $DRNWM_MAX_PARAMS), checked before building it"),
        vae_path: Optional[Path] = typer.Option(None, "--vae-path",
                                                help="local SD-VAE folder (sd-vae-ft-ema, diffusers layout): recorded "
                                                     "as the tokenizer, checked against the model's latents"),
        image_size: Optional[int] = typer.Option(None, "--image-size",
                                                 help="frame size the model was trained at (NWM: 224); default with "
                                                      "--vae-path: latent size x the VAE's downsampling"),
        to_nwm: bool = typer.Option(False, "--to-nwm", help="the other way: a drnwm CDiT folder -> NWM's .pth.tar"),
    ) -> None:
        """Convert an NWM checkpoint (read safely, weights only) to drnwm's model folder, or back with --to-nwm."""
        if to_nwm:
            out = export_nwm_checkpoint(checkpoint, out_dir)
            typer.echo(f"wrote {out} (NWM layout: model, ema, opt, args, epoch, train_steps)")
            return
        model, image_size = convert_nwm_checkpoint(checkpoint, out_dir, which=which, arch=arch, num_heads=num_heads,
                                                   max_params=None if max_params is None else int(max_params),
                                                   vae_path=vae_path, image_size=image_size)
        typer.echo(f"wrote {out_dir} ({count_parameters(model) / 1e6:.1f}M parameters, "
                   f"hidden {model.cfg.hidden_size}, depth {model.cfg.depth}"
                   + (f", {image_size} px, tokenizer sd-vae" if vae_path is not None else "") + ")")
