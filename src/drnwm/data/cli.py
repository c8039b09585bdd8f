"""`drnwm data check` (`drnwm data encode` lives in `drnwm.tokenizers.encode_cli`: it builds a
tokenizer, and the tokenizers sit above data)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from drnwm.data.check import check_dataset
from drnwm.utils.text import rich_literal


def register(app: typer.Typer) -> None:
    @app.command("check")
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
