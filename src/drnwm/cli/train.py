"""`drnwm train`: train / resume a recipe (`drnwm train [run]`), or export a checkpoint for
inference (`drnwm train export`).

    drnwm train --config configs/synthetic-tiny-cdit.yaml [section.key=value ...] [--resume]
    torchrun --nproc_per_node 2 -m drnwm.cli train --config ... (DDP; gloo on CPU, nccl on GPU)
    drnwm train export RUN_DIR|RUN/checkpoint.pt OUT_DIR [--dtype fp16|bf16|fp32] [--weights ema|model]
                       [--overwrite]  (OUT_DIR an earlier export: replace it)

`train` is a group whose default command is `run`: `drnwm train --config X` is `drnwm train run
--config X`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperGroup

from drnwm.errors import ConfigError
from drnwm.train.config import load_config, validate_paths
from drnwm.train.export import export_checkpoint
from drnwm.train.trainer import train


class DefaultRunGroup(TyperGroup):
    """A group whose unknown first word (an option such as --config, or a k=v override) runs the
    default command `run` with every argument."""

    default = "run"

    def resolve_command(self, ctx, args):
        if args and args[0] in self.commands:
            return super().resolve_command(ctx, args)
        return self.default, self.commands[self.default], list(args)

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            # everything belongs to `run` (options, k=v overrides): route it there
            args = [self.default, *args]
        return super().parse_args(ctx, args)


def register(app: typer.Typer) -> None:
    train_app = typer.Typer(
        cls=DefaultRunGroup, no_args_is_help=True,
        help="Train a recipe (cdit | acdit) from a YAML config with section.key=value overrides "
             "(`drnwm train --config X` = `drnwm train run --config X`), or export a run's weights for inference.")
    app.add_typer(train_app, name="train")

    @train_app.command("run", context_settings={"allow_extra_args": False})
    def run_cmd(
        overrides: Optional[list[str]] = typer.Argument(
            None, help="section.key=value overrides, e.g. train.steps=100 optim.lr=1e-4"),
        config: Optional[str] = typer.Option(None, "--config", "-c", help="YAML config (configs/*.yaml)"),
        resume: bool = typer.Option(False, "--resume",
                                    help="continue exactly from train.out_dir/checkpoint.pt (the newest checkpoint)"),
        allow_changes: bool = typer.Option(
            False, "--allow-changes",
            help="--resume: continue with hyperparameters that differ from the run's (else an error); the "
                 "changes are recorded in runs.jsonl, config.json keeps the settings the run started with"),
        keep_last: int = typer.Option(3, "--keep-last", help="numbered checkpoints kept in checkpoints/ (0 = all)"),
        check: bool = typer.Option(False, "--check", help="validate the config and its files, then stop"),
    ) -> None:
        """Train (or --resume) a recipe; writes checkpoints/step_N.pt, checkpoint.pt (the newest), metrics.jsonl."""
        if config is None:
            raise ConfigError("--config CONFIG.yaml is required (see configs/)")
        args = list(overrides or [])
        if args and args[0] == "export":
            raise ConfigError("`export` goes first: drnwm train export CKPT OUT_DIR")
        cfg = load_config(config, args)
        validate_paths(cfg)
        if check:
            typer.echo(f"{config}: ok ({cfg.recipe.name}, {cfg.model.arch}, {cfg.train.steps} steps)")
            return
        if keep_last < 0:
            raise ConfigError(f"--keep-last must be >= 0, got {keep_last}")
        result = train(cfg, resume=resume, allow_changes=allow_changes, keep_last=keep_last)
        if int(os.environ.get("RANK", "0")) == 0:
            h = result["history"]
            word = "stopped" if result.get("stopped") else "done"
            typer.echo(f"{word}: step {result['step']}, last loss {h[-1]:.4f} -> {result['out_dir']}" if h else
                       f"{word}: step {result['step']}")
            if result.get("diagnostics"):  # the CDiT's conditioning probe or the AC-DiT's anchor probe
                typer.echo(result["diagnostics_line"])  # (train/diagnostics.py; the trainer sets both)

    @train_app.command("export")
    def export_cmd(
        checkpoint: Path = typer.Argument(..., help="a run folder (its newest checkpoint) or a checkpoint file"),
        out_dir: Path = typer.Argument(..., help="output folder (model.safetensors + config.json + README.md); "
                                                 "not the run folder itself"),
        dtype: str = typer.Option("fp16", "--dtype", help="fp16 | bf16 | fp32"),
        weights: str = typer.Option("ema", "--weights", help="ema (inference) | model (the raw weights)"),
        overwrite: bool = typer.Option(
            False, "--overwrite",
            help="OUT_DIR holds an earlier export: replace it as a whole, its tokenizer/ too (built beside it, "
                 "then swapped in); without it an earlier export is an error"),
    ) -> None:
        """Export a training checkpoint's EMA (or raw) weights as an inference folder with a model card."""
        out = export_checkpoint(checkpoint, out_dir, dtype=dtype, which=weights, overwrite=overwrite)
        typer.echo(f"exported {checkpoint} ({weights}, {dtype}) -> {out}")
