"""`drnwm eval --checkpoint CKPT --data DIR ...` (run + report), `drnwm eval compare RUN ...`, `drnwm eval
merge RUN ...`, and `drnwm ablate` (the paper's Tables 5 and 6)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional

import typer

from drnwm.cli.options import WorldModelOptions, config_options, parse_list, world_model_options
from drnwm.diffusion.samplers import check_steps
from drnwm.errors import ConfigError
from drnwm.eval.ablate import run_ablation
from drnwm.eval.config import PROTOCOLS, EvalConfig
from drnwm.eval.report import build_report
from drnwm.eval.tables import inference_ablation_table
from drnwm.eval.merge import check_out, clear_earlier_merge, copy_strips, merge_seed_runs
from drnwm.eval.results import load_results, save_results
from drnwm.eval.runner import run_eval
from drnwm.metrics.stats import N_RESAMPLES
from drnwm.rollout import factory as F
from drnwm.utils.distributed import ranks


def parse_seeds(text: str) -> list[int]:
    """--seeds: distinct whole numbers (a repeated seed repeats the same samples: its "spread" over
    seeds would be fake, and n would count one seed twice)."""
    seeds = parse_list(text, int)
    if not seeds:
        raise ConfigError(f"--seeds {text!r}: give at least one sampling seed, e.g. 0,1,2")
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise ConfigError(f"--seeds {text!r}: seed(s) {dup} given more than once; a repeated seed draws the same "
                          "samples, so its spread over seeds would be fake: give distinct seeds")
    return seeds


def parse_horizons(text: str) -> list[float]:
    """--horizons: distinct finite positive seconds."""
    hs = parse_list(text, float)
    if not hs:
        raise ConfigError(f"--horizons {text!r}: give at least one horizon in seconds, e.g. 1,2,4")
    bad = [h for h in hs if not math.isfinite(h) or h <= 0]
    if bad:
        raise ConfigError(f"--horizons {text!r}: every horizon must be a finite number of seconds > 0, got {bad[0]!r}")
    if len(set(hs)) != len(hs):
        raise ConfigError(f"--horizons {text!r}: a horizon is given more than once")
    return hs


MIN_BOOTSTRAP = 100  # paired-bootstrap resamples: below it the 95 % CI's 2.5 % tails are a couple of values


def check_eval_numbers(cases: Optional[int], bootstrap: int, steps: int) -> None:
    """The counts `drnwm eval` takes, before anything is loaded (one-line ConfigErrors)."""
    if cases is not None and cases < 1:
        raise ConfigError(f"--cases must be at least 1 (the first N cases of the index), got {cases}")
    if bootstrap < MIN_BOOTSTRAP:
        raise ConfigError(f"--bootstrap must be at least {MIN_BOOTSTRAP} resamples (default {N_RESAMPLES}; fewer "
                          f"give no usable 95 % CI), got {bootstrap}")
    check_steps(steps)


def parse_protocols(text: str) -> list[str]:
    items = parse_list(text, str)
    if "all" in items:
        return list(PROTOCOLS)
    return items


# the options of EvalConfig given as comma-separated lists
LIST_PARSERS = {"protocols": parse_protocols, "seeds": parse_seeds, "horizons": parse_horizons}
# the EvalConfig options `drnwm ablate` takes (its runs set the others)
ABLATE_OPTIONS = ("cases", "seeds", "horizons", "lpips_backbone")


def register(app: typer.Typer) -> None:
    evaluation = typer.Typer(no_args_is_help=True, help="Evaluation per horizon and paper-style reports.")
    app.add_typer(evaluation, name="eval")

    @evaluation.callback(invoke_without_command=True)
    @world_model_options
    @config_options(EvalConfig, "settings", parsers=LIST_PARSERS)
    def eval_cmd(
        ctx: typer.Context,
        world_model: WorldModelOptions,
        settings: dict,
        data: Optional[Path] = typer.Option(None, "--data", help="dataset folder (GNM layout)"),
        out: Optional[Path] = typer.Option(None, "--out", help="output folder (results.json, tables, plots, report)"),
    ) -> None:
        """Evaluate a world model on NWM's protocols; write results.json and a report."""
        if ctx.invoked_subcommand is not None:
            return
        if not world_model.checkpoint or data is None or out is None:
            raise ConfigError("drnwm eval needs --checkpoint, --data and --out (or use `drnwm eval compare`)")
        check_eval_numbers(settings["cases"], settings["bootstrap"], world_model.steps)
        cfg = EvalConfig(data=str(data), out=str(out), **world_model.settings(), **settings)
        res = run_eval(cfg)
        if not ranks().main:  # under torchrun: rank 0 writes the report
            return
        rep = build_report([res], out / "report", title=f"drnwm eval: {res['name']}")
        typer.echo(f"results: {out / 'results.json'}\nreport:  {rep['html']}")

    @evaluation.command("compare")
    def compare_cmd(
        runs: List[Path] = typer.Argument(..., help="run folders (or results.json files); the first is the baseline"),
        out: Path = typer.Option(..., "--out", help="report folder"),
        names: Optional[str] = typer.Option(None, "--names", help="comma-separated names overriding the runs'"),
        title: str = typer.Option("drnwm comparison", "--title", help="report title"),
        table5: bool = typer.Option(False, "--table5", help="also lay the runs out as Table 5 (AR vs anchor, same model)"),
    ) -> None:
        """Side-by-side tables (Gain (%) = last run vs the first; paired 95% CI and win rate when both were
        scored on the same cases), each run's table vs copy-last, plots and strips from saved runs."""
        loaded = [load_results(r) for r in runs]
        for r, n in zip(loaded, F.parse_names(names, len(loaded)) or []):
            r["name"] = n
        extra = [inference_ablation_table(loaded)] if table5 else []
        rep = build_report(loaded, out, title=title, extra_tables=extra)
        typer.echo(f"report: {rep['html']}\n        {rep['markdown']}")

    @evaluation.command("merge")
    def merge_cmd(
        runs: List[Path] = typer.Argument(..., help="run folders (or results.json files) that differ only in their seeds"),
        out: Path = typer.Option(..., "--out", help="output folder (results.json, strips, report)"),
        accept_checkpoint: List[str] = typer.Option(
            [], "--accept-checkpoint",
            help="a run's checkpoint_sha256 to treat as the first run's weights (repeatable); only after "
                 "checking that the weights are the same, e.g. the folder changed only in its README; "
                 "recorded in the merged results"),
    ) -> None:
        """Merge runs on other sampling seeds of the same evaluation into one (e.g. seed 0 + seeds 1,2)."""
        loaded = [load_results(r) for r in runs]
        check_out(loaded, out)
        merged = merge_seed_runs(loaded, accept_checkpoints=accept_checkpoint)
        clear_earlier_merge(out)  # an earlier merge's strips / report files must not outlive it
        out.mkdir(parents=True, exist_ok=True)
        merged["config"]["out"] = str(out)
        save_results(out / "results.json", merged)
        copy_strips(loaded, out)
        merged["_path"] = str(out / "results.json")
        rep = build_report([merged], out / "report", title=f"drnwm eval: {merged['name']} (merged seeds)")
        typer.echo(f"results: {out / 'results.json'} (seeds {merged['config']['seeds']})\nreport:  {rep['html']}")

    @app.command("ablate")
    @world_model_options
    @config_options(EvalConfig, "settings", only=ABLATE_OPTIONS, parsers=LIST_PARSERS)
    def ablate_cmd(
        world_model: WorldModelOptions,
        settings: dict,
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        tables: str = typer.Option("5,6", "--tables", help="which tables: 5, 6 or 5,6"),
        intervals: str = typer.Option("4,3,2", "--intervals", help="anchor intervals in frames (Int. = I - 1)"),
        ar_steps: str = typer.Option("1,4", "--ar-steps",
                                     help="Table 5's AR rows: frames between targets (1 = 4 fps, 4 = 1 fps at 4 Hz)"),
    ) -> None:
        """Table 5 (AR vs anchor inference, same model) and Table 6 (future / mask / chunk on-off) of an AC-DiT."""
        model = {**world_model.settings(), "checkpoint": world_model.spec()}
        check_steps(world_model.steps)
        anchor_intervals = parse_list(intervals, int)
        if not anchor_intervals:
            raise ConfigError(f"--intervals {intervals!r}: give at least one anchor interval, e.g. 4,3,2")
        res = run_ablation(data=str(data), out=out, tables=tuple(parse_list(tables, str)),
                           intervals=tuple(anchor_intervals), default_interval=anchor_intervals[0],
                           ar_steps=tuple(parse_list(ar_steps, int)), **model, **settings)
        if not ranks().main:
            return
        for t in res["tables"]:
            typer.echo(t.markdown())
        typer.echo(f"report: {res['report']}")
