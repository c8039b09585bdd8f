"""`drnwm train`: train / resume a recipe, or export a checkpoint for inference.

    drnwm train --config configs/synthetic-tiny-cdit.yaml [section.key=value ...] [--resume]
    torchrun --nproc_per_node 2 -m drnwm.cli train --config ... (DDP; gloo on CPU, nccl on GPU)
    drnwm train export RUN/checkpoint.pt OUT_DIR [--dtype fp16|bf16|fp32] [--weights ema|model]
"""

from __future__ import annotations

from typing import Optional

import typer

from drnwm.errors import ConfigError


def register(app: typer.Typer) -> None:
    @app.command(
        "train",
        context_settings={"allow_extra_args": False},
        help="Train a recipe (cdit | acdit) from a YAML config with section.key=value overrides; "
             "`drnwm train export CKPT OUT_DIR` exports EMA weights for inference.",
    )
    def train_cmd(
        args: Optional[list[str]] = typer.Argument(
            None, help="section.key=value overrides, e.g. train.steps=100 optim.lr=1e-4; "
                       "or: export CKPT OUT_DIR"),
        config: Optional[str] = typer.Option(None, "--config", "-c", help="YAML config (configs/*.yaml)."),
        resume: bool = typer.Option(False, "--resume", help="Continue exactly from train.out_dir/checkpoint.pt."),
        dtype: str = typer.Option("fp16", "--dtype", help="export: fp16 | bf16 | fp32."),
        weights: str = typer.Option("ema", "--weights", help="export: ema | model."),
        check: bool = typer.Option(False, "--check", help="Validate the config and its files, then stop."),
    ) -> None:
        args = list(args or [])
        if args and args[0] == "export":
            if len(args) != 3:
                raise ConfigError("usage: drnwm train export CKPT OUT_DIR [--dtype fp16|bf16|fp32]")
            from drnwm.train.export import export_checkpoint

            out = export_checkpoint(args[1], args[2], dtype=dtype, which=weights)
            typer.echo(f"exported {args[1]} ({weights}, {dtype}) -> {out}")
            return
        if config is None:
            raise ConfigError("--config CONFIG.yaml is required (see configs/)")
        from drnwm.train.config import load_config, validate_paths

        cfg = load_config(config, args)
        validate_paths(cfg)
        if check:
            typer.echo(f"{config}: ok ({cfg.recipe.name}, {cfg.model.arch}, {cfg.train.steps} steps)")
            return
        from drnwm.train.trainer import train

        result = train(cfg, resume=resume)
        if int(__import__("os").environ.get("RANK", "0")) == 0:
            h = result["history"]
            typer.echo(f"done: step {result['step']}, last loss {h[-1]:.4f} -> {result['out_dir']}" if h else
                       f"done: step {result['step']}")
            d = result.get("diagnostics")
            if d:
                typer.echo(f"held-out x0-MSE at t in [500, 1000): true context {d['x0_mse_true']:.4f}, swapped context "
                           f"{d['x0_mse_ctx_swap']:.4f} ({d['ctx_gap']:.2f}x), swapped action {d['x0_mse_act_swap']:.4f} "
                           f"({d['act_gap']:.2f}x), copy-last {d['x0_mse_copy_last']:.4f}")
