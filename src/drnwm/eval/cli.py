"""`drnwm eval --checkpoint CKPT --data DIR ...` (run + report) and `drnwm eval compare RUN ...`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional

import typer

from drnwm.diffusion.samplers import check_steps
from drnwm.errors import ConfigError
from drnwm.eval.report import build_report, inference_ablation_table
from drnwm.eval.merge import check_out, clear_earlier_merge, copy_strips, merge_seed_runs
from drnwm.eval.results import load_results, save_results
from drnwm.eval.runner import EvalConfig, run_eval
from drnwm.eval.stats import N_RESAMPLES
from drnwm.rollout import factory as F


def parse_list(text: str, kind=float) -> list:
    try:
        return [kind(x) for x in str(text).replace(" ", "").split(",") if x != ""]
    except ValueError as e:
        raise ConfigError(f"cannot read the list {text!r} ({e})") from e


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
        return ["time", "rollout", "planning"]
    return items


def register(app: typer.Typer) -> None:
    @app.callback(invoke_without_command=True)
    def eval_cmd(
        ctx: typer.Context,
        checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=F.CHECKPOINT_HELP),
        data: Optional[Path] = typer.Option(None, "--data", help="dataset folder (GNM layout)"),
        protocol: str = typer.Option("rollout", "--protocol", help="time | rollout | planning | all (comma-separated ok)"),
        mode: str = typer.Option(F.DEFAULT_MODE, "--mode", help=F.MODE_HELP),
        out: Optional[Path] = typer.Option(None, "--out", help="output folder (results.json, tables, plots, report)"),
        cases: Optional[int] = typer.Option(None, "--cases", help=F.CASES_HELP),
        seeds: str = typer.Option("0,1,2", "--seeds", help="sampling seeds, e.g. 0,1,2"),
        steps: int = typer.Option(50, "--steps", help=F.STEPS_HELP),
        sampler: str = typer.Option("ddim", "--sampler", help=F.SAMPLER_HELP),
        horizons: str = typer.Option("1,2,4,8,16", "--horizons", help="horizons in seconds"),
        interval: int = typer.Option(4, "--interval", help="anchor interval in frames (anchor mode)"),
        step: int = typer.Option(1, "--step",
                                 help="AR rollout: frames between targets; 1 = NWM's 4 fps rollout, 4 = its 1 fps "
                                      "rollout (at 4 Hz data)"),
        chunk_context: str = typer.Option("rolling", "--chunk-context", help=F.CHUNK_CONTEXT_HELP),
        name: Optional[str] = typer.Option(None, "--name", help="method name in tables"),
        lpips_backbone: Optional[str] = typer.Option(None, "--lpips-backbone", help="AlexNet weights file (else $DRNWM_LPIPS_BACKBONE)"),
        dreamsim_dir: Optional[str] = typer.Option(None, "--dreamsim-dir", help="DreamSim weights folder (else $DRNWM_DREAMSIM_DIR)"),
        fid: bool = typer.Option(True, "--fid/--no-fid", help="compute the Inception metrics (FID, KID, feature distances)"),
        geometric: bool = typer.Option(True, "--geometric/--no-geometric", help="compute ED / SE / GT-RE"),
        baselines: bool = typer.Option(True, "--baselines/--no-baselines",
                                       help="also score copy-last (+ the oracle on the synthetic world) through the "
                                            "model's tokenizer, with paired 95% CIs and win rates vs copy-last"),
        flow: bool = typer.Option(True, "--flow/--no-flow", help="flow EPE vs the exact flow (synthetic world)"),
        bootstrap: int = typer.Option(2000, "--bootstrap", help="paired bootstrap resamples"),
        vae_path: Optional[Path] = typer.Option(None, "--vae-path", help=F.VAE_HELP),
        device: str = typer.Option("cpu", "--device", help=F.DEVICE_HELP),
        fast: bool = typer.Option(False, "--fast", help=F.FAST_HELP),
        compile: bool = typer.Option(False, "--compile", help=F.COMPILE_HELP),
        future: Optional[bool] = typer.Option(None, "--future/--no-future",
                                              help="AC-DiT: condition the chunk frames on the future anchor "
                                                   "(default: as trained); Table 6's switch"),
        mask: Optional[bool] = typer.Option(None, "--mask/--no-mask",
                                            help="AC-DiT: epipolar masks at inference (default: as trained)"),
        chunk_attn: Optional[bool] = typer.Option(None, "--chunk-attn/--no-chunk-attn",
                                                  help="AC-DiT: chunk attention at inference (default: as trained)"),
        mask_correspondences: str = typer.Option(
            "matcher", "--mask-correspondences",
            help="AC-DiT with masks: matcher (the checkpoint's matcher on p and the generated anchor; paper-like) | "
                 "exact (the synthetic world's depth: PRIVILEGED, the masks' upper bound, labelled as such)"),
        save_frames: bool = typer.Option(False, "--save-frames",
                                         help="also write every case's predicted, true and last observed frames "
                                              "(uint8) to frames_<protocol>.npz"),
        anchor_checkpoint: Optional[str] = typer.Option(
            None, "--anchor-checkpoint",
            help="diagnostic: this world model makes the anchors (every request without a future anchor) and "
                 "--checkpoint fills the chunks, e.g. one AC-DiT given another model's anchors"),
    ) -> None:
        """Evaluate a world model on NWM's protocols; write results.json and a report."""
        if ctx.invoked_subcommand is not None:
            return
        if not checkpoint or data is None or out is None:
            raise ConfigError("drnwm eval needs --checkpoint, --data and --out (or use `drnwm eval compare`)")
        check_eval_numbers(cases, bootstrap, steps)
        cfg = EvalConfig(checkpoint=checkpoint, data=str(data), out=str(out), protocols=parse_protocols(protocol),
                         mode=mode, cases=cases, seeds=parse_seeds(seeds), steps=steps, sampler=sampler,
                         horizons=parse_horizons(horizons), interval=interval, step=step, chunk_context=chunk_context, name=name,
                         lpips_backbone=lpips_backbone, dreamsim_dir=dreamsim_dir, fid=fid, geometric=geometric,
                         baselines=baselines, flow=flow, bootstrap=bootstrap, device=device, fast=fast,
                         compile=compile, vae_path=None if vae_path is None else str(vae_path),
                         use_future=future, use_mask=mask, use_chunk_attn=chunk_attn,
                         anchor_checkpoint=anchor_checkpoint, save_frames=save_frames,
                         mask_correspondences=mask_correspondences)
        res = run_eval(cfg)
        rep = build_report([res], out / "report", title=f"drnwm eval: {res['name']}")
        typer.echo(f"results: {out / 'results.json'}\nreport:  {rep['html']}")

    @app.command("compare")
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

    @app.command("merge")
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
