"""`drnwm serve`: the interactive page in the browser (`drnwm.serve`, docs/serve.md)."""

from __future__ import annotations

import inspect

import typer

from drnwm.errors import ConfigError
from drnwm.rollout import factory as F
from drnwm.serve.app import DEFAULT_PORT
from drnwm.serve.session import DEFAULT_BASELINE, DEFAULT_CHECKPOINT, ServeModels, time_presses

DEFAULTS = {name: p.default for name, p in inspect.signature(ServeModels.load).parameters.items()}


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve_cmd(
        checkpoint: str = typer.Option(DEFAULT_CHECKPOINT, "--checkpoint",
                                       help="DR-NWM pane's world model (anchor-guided): a shipped checkpoint name or a "
                                            "checkpoint folder"),
        baseline: str = typer.Option(DEFAULT_BASELINE, "--baseline",
                                     help="NWM pane's world model (autoregressive): a shipped checkpoint name or a "
                                          "checkpoint folder"),
        port: int = typer.Option(DEFAULT_PORT, "--port", help="TCP port of the page"),
        host: str = typer.Option("127.0.0.1", "--host", help="address to listen on (127.0.0.1: this machine only)"),
        steps: int = typer.Option(DEFAULTS["steps"], "--steps", help="DDIM steps per predicted frame"),
        seed: int = typer.Option(DEFAULTS["seed"], "--seed", help=F.SEED_HELP),
        threads: int = typer.Option(0, "--threads", help="torch threads (0: torch's default)"),
        time_only: int = typer.Option(0, "--time-presses",
                                      help="no page: drive N forward presses from start case 0, print the seconds per "
                                           "step of each pane and exit"),
    ) -> None:
        """Interactive page in the browser: drive the oracle, NWM and DR-NWM side by side on the synthetic world."""
        if threads < 0 or time_only < 0:
            raise ConfigError("--threads and --time-presses must be >= 0")
        if threads:
            import torch

            torch.set_num_threads(threads)
        models = ServeModels.load(checkpoint, baseline, steps=steps, seed=seed)
        if time_only:
            for line in time_presses(models, time_only):
                typer.echo(line)
            return
        from drnwm.serve.app import launch

        typer.echo(f"drnwm serve: http://{host}:{port}/ (Ctrl+C stops it)")
        launch(models, host=host, port=port)
