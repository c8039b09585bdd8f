"""`drnwm demo --out DIR` (what `make demo` runs): the whole pipeline on the synthetic world
(`drnwm.demo.run_demo`)."""

from __future__ import annotations

import inspect
from pathlib import Path

import typer

from drnwm.cli.options import parse_list
from drnwm.demo import run_demo
from drnwm.errors import ConfigError

DEFAULTS = {name: p.default for name, p in inspect.signature(run_demo).parameters.items()}  # run_demo's


def _csv(values) -> str:
    return ",".join(f"{v:g}" for v in values)


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(Path("outputs/demo"), "--out", help="output folder"),
        cases: int = typer.Option(DEFAULTS["cases"], "--cases", help="test cases"),
        seeds: str = typer.Option(_csv(DEFAULTS["seeds"]), "--seeds", help="sampling seeds"),
        steps: int = typer.Option(DEFAULTS["steps"], "--steps", help="DDIM steps"),
        horizons: str = typer.Option(_csv(DEFAULTS["horizons"]), "--horizons", help="seconds"),
        random_weights: bool = typer.Option(False, "--random-weights", help="use random-weight models"),
        ablation: bool = typer.Option(False, "--ablation/--no-ablation",
                                      help="also Table 5 (AC-DiT with AR rollout; adds a third run)"),
    ) -> None:
        """Generate a held-out synthetic split, run NWM vs DR-NWM, write an HTML + Markdown report."""
        s = parse_list(seeds, int)
        if not s:
            raise ConfigError("--seeds needs at least one seed")
        res = run_demo(out, cases=cases, seeds=s, steps=steps, horizons=parse_list(horizons),
                       random_weights=random_weights, ablation=ablation)
        parts = ", ".join(f"{k} {v:.0f} s" for k, v in res["stages_s"].items())
        typer.echo(f"demo finished in {res['wall_s']:.0f} s ({'trained' if res['trained'] else 'random-weight'} "
                   f"models; {parts})")
        typer.echo(f"report: {res['report']}\n        {res['markdown']}")
