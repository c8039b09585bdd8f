"""`drnwm probe ...`: what a trained model uses (`drnwm.probes`): `anchor` (its future anchor, the
masks' effect), `chunks` / `chunks-compare` (teacher-forced chunks), `conditioning` (does a CDiT use its context and its
actions)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from drnwm.probes.conditioning import (DEFAULT_T_RANGE, format_conditioning_probe, parse_int_pair,
                                      run_conditioning_probe)
from drnwm.rollout.factory import DEVICE_HELP
from drnwm.rollout.model import DEFAULT_DEVICE
from drnwm.utils.io import atomic_write_json


def _check_out_file(out: Path, error) -> None:
    """--out must be a file to write: refused before any work when it is a folder, FIFO, device..."""
    if os.path.lexists(out) and not out.is_file():
        raise error(f"--out {out}: exists and is not a regular file")


def register(app: typer.Typer) -> None:
    probe = typer.Typer(no_args_is_help=True,
                        help="Probes of what a trained model uses (its future anchor, the masks' effect).")
    app.add_typer(probe, name="probe")

    @probe.command("anchor")
    def anchor_cmd(
        checkpoint: Path = typer.Option(..., "--checkpoint", help="AC-DiT checkpoint folder (an export)"),
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        split: str = typer.Option("val", "--split", help="held-out split (choices are made on val)"),
        samples: int = typer.Option(96, "--samples", help="held-out chunks"),
        chunk_size: Optional[int] = typer.Option(None, "--chunk-size", help="frames per chunk (default: the model's)"),
        masks: str = typer.Option("exact,poses", "--masks",
                                  help="mask sources applied at inference: exact (synthetic world, PRIVILEGED), poses"),
        seed: int = typer.Option(0, "--seed", help="seed of the chunk draw, t and noise"),
        out: Optional[Path] = typer.Option(None, "--out", help="also write the figures as JSON here"),
    ) -> None:
        """Anchor use and mask effect: held-out chunk x0-MSE with a swapped / no anchor and with masks."""
        from drnwm.errors import OutputError
        from drnwm.probes.anchor import anchor_probe, check_probe_request, format_probe

        check_probe_request(samples, chunk_size)  # before the model is loaded
        if out is not None:
            _check_out_file(out, OutputError)
        res = anchor_probe(checkpoint, data, split=split, samples=samples, chunk_size=chunk_size,
                           mask_sources=tuple(m for m in masks.split(",") if m), seed=seed)
        typer.echo(format_probe(res))
        if out is not None:
            atomic_write_json(out, res)
            typer.echo(f"wrote {out}")

    @probe.command("chunks")
    def chunks_cmd(
        checkpoint: Path = typer.Option(..., "--checkpoint", help="AC-DiT checkpoint folder (an export), or oracle / "
                                                                  "copy-last for the reference rows"),
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        out: Path = typer.Option(..., "--out", help="JSON file of the per-chunk results"),
        split: str = typer.Option("test", "--split", help="split of the chunks (the final test: test)"),
        chunks: int = typer.Option(300, "--chunks", help="chunks per chunk length"),
        chunk_sizes: str = typer.Option("3,2,1", "--chunk-sizes", help="chunk lengths (the paper's intervals)"),
        masks: str = typer.Option("as trained", "--masks", help="as trained | exact | matcher | off"),
        steps: int = typer.Option(10, "--steps", help="DDIM steps"),
        seed: int = typer.Option(0, "--seed", help="seed of the sampling noise"),
        case_seed: int = typer.Option(0, "--case-seed", help="seed of the chunk draw (keep it to pair runs)"),
        keep_frames: int = typer.Option(3, "--keep-frames", help="store the frames of the first N chunks of each "
                                                                   "length (for `chunks-compare --strip`)"),
    ) -> None:
        """Teacher-forced chunks (true past frame and anchor): Sampson error, ED, PSNR per chunk."""
        from drnwm.data.gnm import GNMDataset
        from drnwm.errors import ConfigError, OutputError
        from drnwm.probes.chunks import (MASK_CHOICES, applied_masks, check_chunk_request, chunk_cases,
                                         chunks_fingerprint, load_chunk_model, parse_chunk_sizes, summarize,
                                         teacher_forced_chunks)

        # every argument checked before the model is loaded or anything is generated
        sizes = parse_chunk_sizes(chunk_sizes)
        check_chunk_request(chunks, sizes)
        if masks not in MASK_CHOICES:
            raise ConfigError(f"--masks {masks!r}: use one of {' | '.join(MASK_CHOICES)}")
        if steps < 1:
            raise ConfigError(f"--steps must be >= 1 (DDIM steps), got {steps}")
        if keep_frames < 0:
            raise ConfigError(f"--keep-frames must be >= 0, got {keep_frames}")
        _check_out_file(out, OutputError)
        ds = GNMDataset(data)
        wm, trained = load_chunk_model(checkpoint, ds, steps=steps, masks=masks)
        n_ctx = int(getattr(getattr(getattr(wm, "model", None), "cfg", None), "context_size", 1))
        cases = chunk_cases(ds, split, chunks, chunk_sizes=sizes, num_context=n_ctx, seed=case_seed)
        fingerprint = chunks_fingerprint(ds, cases, n_ctx)  # the contents of what the chunks read
        res = []
        for K in sizes:  # one call per length, so each length keeps the frames of its first chunks
            res += teacher_forced_chunks(wm, ds, [c for c in cases if c[2] == K], seed=seed, keep_frames=keep_frames)
        for r in res:
            if "images" in r:
                r["images"] = r["images"].tolist()
        payload = {"checkpoint": str(checkpoint), "data": str(data), "split": split,
                   "masks": applied_masks(wm),  # what was applied (after the run), not what was asked
                   "masks_requested": masks, "trained_masks": trained, "steps": steps, "seed": seed,
                   "case_seed": case_seed, "data_fingerprint": fingerprint,
                   "cases": [[t, int(c), int(K)] for t, c, K in cases], "notes": list(getattr(wm, "notes", [])),
                   "chunks": res}
        atomic_write_json(out, payload)
        typer.echo(summarize(res))
        typer.echo(f"wrote {out}")

    @probe.command("chunks-compare")
    def chunks_compare_cmd(
        runs: list[str] = typer.Argument(..., help="`probe chunks` JSON files; the first is the reference; "
                                                   "A.json+B.json pools runs (e.g. an arm's training seeds): "
                                                   "the metric averaged per chunk"),
        metric: str = typer.Option("se", "--metric", help="se | ed | inliers | psnr"),
        strip: Optional[Path] = typer.Option(None, "--strip", help="also write a PNG: per stored chunk, the truth "
                                                                     "and each run's generated frames"),
    ) -> None:
        """Paired relative change of each run against the first, per chunk length and over all."""
        import numpy as np
        from PIL import Image

        from drnwm.errors import ConfigError, DataError
        from drnwm.probes.chunks import (METRICS, check_same_cases, compare_runs, pool_runs, read_chunk_run,
                                          strip_image)
        from drnwm.utils.io import atomic_open

        if metric not in METRICS:
            raise ConfigError(f"--metric {metric!r}: use one of {' | '.join(METRICS)}")
        groups = [[Path(p) for p in r.split("+")] for r in runs]
        if strip is not None and any(len(g) > 1 for g in groups):
            raise ConfigError("--strip draws one run's frames per row: give single runs, not pooled ones (A+B)")
        loaded = [pool_runs([read_chunk_run(p, metric) for p in g], [str(p) for p in g], metric) if len(g) > 1
                  else read_chunk_run(g[0], metric) for g in groups]
        check_same_cases(loaded, runs)
        typer.echo(compare_runs(loaded, runs, metric))
        if strip is not None:
            stored = [i for i, r in enumerate(loaded[0]["chunks"]) if "images" in r]
            try:
                rows = [[{"images": np.asarray(run["chunks"][i]["images"], np.uint8)} for run in loaded]
                        for i in stored if all("images" in run["chunks"][i] for run in loaded)]
            except (TypeError, ValueError, OverflowError) as e:
                raise DataError(f"stored frames are not uint8 images ({type(e).__name__}); "
                                "re-run probe chunks") from None
            if any(im["images"].ndim != 5 or im["images"].shape[0] != 2 or im["images"].shape[-1] != 3
                   or im["images"].shape[1:] != row[0]["images"].shape[1:] for row in rows for im in row):
                raise DataError("stored frames of the runs are not (2, K + 2, H, W, 3) images of one size; "
                                "re-run probe chunks")
            if not rows:
                raise DataError("the runs stored no frames (probe chunks --keep-frames)")
            with atomic_open(strip, "wb") as f:
                Image.fromarray(strip_image(rows, [str(r) for r in runs])).save(f, format="PNG")
            typer.echo(f"wrote {strip}: {len(rows)} chunks, rows = truth, " + ", then ".join(str(r) for r in runs))

    @probe.command("conditioning")
    def conditioning_cmd(
        checkpoint: Path = typer.Option(..., "--checkpoint", help="a CDiT run's training checkpoint.pt (its EMA and "
                                                                  "raw weights) or an exported folder"),
        data: Optional[Path] = typer.Option(None, "--data", help="dataset folder (default: the run's data.root)"),
        split: str = typer.Option("val", "--split", help="held-out split of the samples"),
        samples: int = typer.Option(128, "--samples", help="held-out samples (evenly spaced over the split's)"),
        seed: int = typer.Option(0, "--seed", help="seed of the goal draw, t, noise and the bootstrap (0: the "
                                                   "training run's own probe)"),
        compare: Optional[Path] = typer.Option(None, "--compare", help="a second checkpoint or folder: paired "
                                                                        "difference of the true-context x0-MSE"),
        t_range: str = typer.Option(",".join(map(str, DEFAULT_T_RANGE)), "--t-range",
                                    help="LO,HI: the timesteps t in [LO, HI) probed"),
        offsets: Optional[str] = typer.Option(None, "--offsets", help="LO-HI: one goal uniform in [LO, HI] frames "
                                                                      "ahead (default: the recipe's offsets)"),
        device: str = typer.Option(DEFAULT_DEVICE, "--device", help=DEVICE_HELP),
        out: Optional[Path] = typer.Option(None, "--out", help="also write the figures as JSON here"),
    ) -> None:
        """Context and action use of a CDiT: held-out x0-MSE with the true, a swapped context and a swapped action."""
        from drnwm.errors import OutputError

        pair = parse_int_pair(t_range, ",", "--t-range")
        lo_hi = None if offsets is None else parse_int_pair(offsets, "-", "--offsets")
        if out is not None:
            _check_out_file(out, OutputError)
        res = run_conditioning_probe(checkpoint, data, split, samples, seed, compare=compare, t_range=pair,
                                     offsets=lo_hi, device=device)
        typer.echo(format_conditioning_probe(res))
        if out is not None:
            atomic_write_json(out, res)
            typer.echo(f"wrote {out}")
