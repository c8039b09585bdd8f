"""`drnwm convert-nwm IN.pth.tar OUT_DIR`: an NWM checkpoint -> model.safetensors + config.json."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("convert-nwm")
    def convert_nwm(
        checkpoint: Path = typer.Argument(..., help="NWM checkpoint, e.g. cdit_xl_100000.pth.tar"),
        out_dir: Path = typer.Argument(..., help="output folder (model.safetensors + config.json)"),
        which: str = typer.Option("ema", help="'ema' (inference weights) or 'model'"),
        arch: Optional[str] = typer.Option(None, help="size preset (CDiT-XL/2, ...); default: inferred"),
        max_params: Optional[float] = typer.Option(None, help="refuse a model with more parameters than this "
                                                   "(default 4e9 or $DRNWM_MAX_PARAMS), checked before building it"),
    ) -> None:
        """Convert an NWM checkpoint (read safely, weights only) to drnwm's model folder; non-finite weights are refused."""
        from drnwm.models.cdit import count_parameters
        from drnwm.models.checkpoint import load_nwm_checkpoint, save_pretrained

        model = load_nwm_checkpoint(checkpoint, which=which, arch=arch,
                                    max_params=None if max_params is None else int(max_params))
        save_pretrained(model, out_dir, extra_config={"source": {"nwm_checkpoint": str(checkpoint), "which": which}})
        typer.echo(f"wrote {out_dir} ({count_parameters(model) / 1e6:.1f}M parameters, "
                   f"hidden {model.cfg.hidden_size}, depth {model.cfg.depth})")
