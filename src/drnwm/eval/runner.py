"""`drnwm eval`: run NWM's evaluation protocols with a world model and write results.json.

`run_eval` checks the settings, loads the dataset, the metrics (`drnwm.eval.metric_set`) and the
world model (`drnwm.rollout.factory.load_world_model`), runs each protocol of `cfg.protocols`
(`drnwm.eval.protocols`: time, rollout, planning) and writes what they return, one section each.
Per sampling seed every metric is computed over all cases; results report mean and std over seeds.

Beside the model, each time / rollout section scores reference rows through the SAME tokenizer
and metrics (`drnwm.eval.scoring.reference_predictions`): copy-last (the last context frame for
every horizon) and, on the synthetic world, the oracle (the frame rendered at the commanded pose).
Per-case values (cases x seeds) of every paired metric are stored, and the model's paired
difference to copy-last gets a bootstrap 95 % CI over cases and a win rate
(`drnwm.metrics.stats`). On the synthetic world (its true geometry: `drnwm.synthetic.ground_truth`)
a dense geometric metric is added: Farneback flow from the last real frame to the prediction vs
the exact flow from true depth and the commanded pose (`drnwm.eval.flow`).

Under torchrun (`drnwm.utils.distributed`) every rank loads the data, the metrics and the world
model, rolls out and scores its block of each protocol's cases; rank 0 merges them, computes what
is over the set (means, FID / KID, bootstrap CIs) and alone writes the output folder, so
results.json is the one a single process writes with the same seeds (timing fields aside).
"""

from __future__ import annotations

import io
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from drnwm.utils.fingerprint import content_fingerprint
from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.protocols import PROTOCOLS, EvalRun
from drnwm.eval.results import SCHEMA, save_results
from drnwm.masks.chunk import GateStats
from drnwm.metrics.perceptual import PSNR_CAP_DB
from drnwm.rollout.factory import context_frames, load_world_model
from drnwm.rollout.inference_masks import mask_gating, reset_gate_stats
from drnwm.synthetic.ground_truth import ground_truth_geometry
from drnwm.utils.distributed import ranks as process_ranks
from drnwm.utils.io import atomic_write_bytes
from drnwm.utils.provenance import code_version


def ar_label(step: int, fps: float) -> str:
    """'ar 4 fps' / 'ar 1 fps': the AR protocol named as NWM names it (calls per second)."""
    return f"ar {fps / step:g} fps"


def run_eval(cfg: EvalConfig, metrics: MetricSet | None = None, world_model=None) -> dict:
    """Run cfg.protocols and write `cfg.out/results.json` (+ strips.npz). Returns the results dict
    (under torchrun: rank 0's, on every rank; only rank 0 writes)."""
    t_start = time.perf_counter()
    ranks = process_ranks(cfg.device)
    if not ranks.main:
        cfg = replace(cfg, progress=False)  # one set of progress bars: rank 0's
    if cfg.mode not in ("ar", "anchor"):
        raise ConfigError(f"--mode must be ar or anchor, got {cfg.mode!r}")
    for p in cfg.protocols:
        if p not in PROTOCOLS:
            raise ConfigError(f"unknown protocol {p!r}; use time, rollout, planning or all")
    if not cfg.seeds:
        raise ConfigError("at least one seed is needed")
    if isinstance(cfg.step, bool) or not isinstance(cfg.step, int) or cfg.step < 1:
        raise ConfigError(f"--step must be a whole number of frames >= 1, got {cfg.step!r}")
    if cfg.step != 1 and cfg.mode != "ar":
        raise ConfigError(f"--step {cfg.step} applies to the AR rollout (--mode ar) only; the anchor-guided "
                          "schedule is set by --interval")
    root = Path(cfg.data)
    dataset = GNMDataset(root)
    fps = dataset.config.fps
    camera = dataset.camera
    out = Path(cfg.out)
    if ranks.main:
        out.mkdir(parents=True, exist_ok=True)
    say = tqdm.write if cfg.progress else (lambda _msg: None)
    if metrics is None:
        say("loading the metrics (LPIPS, DreamSim, FID Inception where available) ...")
        metrics = MetricSet(cfg.lpips_backbone, cfg.lpips_random, cfg.dreamsim_dir, cfg.fid, cfg.device)
    if world_model is None:
        say(f"loading the world model {cfg.checkpoint} ...")
    wm = world_model or load_world_model(
        cfg.checkpoint, dataset, sampler=cfg.sampler, steps=cfg.steps, device=cfg.device, max_batch=cfg.max_batch,
        fast=cfg.fast, compile=cfg.compile, vae_path=cfg.vae_path, use_future=cfg.use_future, use_mask=cfg.use_mask,
        use_chunk_attn=cfg.use_chunk_attn, mask_correspondences=cfg.mask_correspondences,
        anchor_spec=cfg.anchor_checkpoint)
    reset_gate_stats(wm)  # count this run's gated mask triplets only
    truth = ground_truth_geometry(root, camera)
    h_secs = [float(h) for h in cfg.horizons]
    h_frames = [int(round(h * fps)) for h in h_secs]
    if any(h < 1 for h in h_frames):
        raise ConfigError(f"horizons {cfg.horizons} s must each be at least one frame at {fps} fps")
    protocols = [PROTOCOLS[p] for p in cfg.protocols]
    for protocol in protocols:
        protocol.check(cfg, h_frames, fps)
    name = cfg.name or (f"{Path(cfg.checkpoint).name} ({ar_label(cfg.step, fps) if cfg.mode == 'ar' else cfg.mode}"
                        + (f", anchors from {Path(cfg.anchor_checkpoint).name})" if cfg.anchor_checkpoint else ")"))
    results = {"schema": SCHEMA, "name": name, "horizons": h_secs, "protocols": {},
               "config": {k: v for k, v in asdict(cfg).items() if k not in ("progress",)},
               "notes": list(getattr(wm, "notes", []))}
    results["config"]["protocol"] = ",".join(cfg.protocols)
    # the weights' identity apart from their path: `eval merge` accepts seed runs of the same weights
    # made from another copy of the checkpoint
    results["config"]["checkpoint_sha256"] = content_fingerprint(cfg.checkpoint)
    # the same without the folder's docs (README edits): what `eval merge` compares when both runs have it
    results["config"]["checkpoint_weights_sha256"] = content_fingerprint(cfg.checkpoint, skip_docs=True)
    if cfg.anchor_checkpoint:
        results["config"]["anchor_checkpoint_weights_sha256"] = content_fingerprint(cfg.anchor_checkpoint,
                                                                                    skip_docs=True)
    results["code"] = code_version()  # which code measured this (docs/eval.md)
    run = EvalRun(cfg, dataset, wm, metrics, truth, h_secs, h_frames,
                  num_context=context_frames(wm, dataset),  # the model's own (oracle / copy-last: the dataset's)
                  name=name, out=out, notes=results["notes"], say=say, ranks=ranks)
    for protocol in protocols:
        results["protocols"][protocol.name] = protocol.run(run)
    if ranks.distributed:
        _merge_gate_stats(wm, ranks)
        if not ranks.main:
            return ranks.broadcast(None)
    gating = mask_gating(wm)  # None when the world model uses no masks
    if gating is not None:
        results["mask_gating"] = gating
        results["notes"] = [n for n in results["notes"] if not n.startswith("masks requested")] + [gating["note"]]
        if gating["warn"]:
            say(f"warning: {gating['note']}")
    results["unavailable"] = metrics.unavailable()
    results["psnr_cap_db"] = PSNR_CAP_DB
    results["wall_s"] = time.perf_counter() - t_start
    if run.strips:
        buf = io.BytesIO()
        np.savez_compressed(buf, **run.strips)
        atomic_write_bytes(out / "strips.npz", buf.getvalue())
    save_results(out / "results.json", results)
    results["_path"] = str(out / "results.json")
    return ranks.broadcast(results)


def _merge_gate_stats(wm, ranks) -> None:
    """Every rank's count of gated mask triplets, summed into rank 0's world model."""
    blocks = ranks.gather(getattr(wm, "mask_stats", None))
    if not ranks.main or all(b is None for b in blocks):
        return
    total = GateStats()
    for b in blocks:
        if b is not None:
            total.triplets += b.triplets
            total.gated += b.gated
            total.restricting += b.restricting
            for frame, (triplets, gated) in b.by_anchor.items():
                total.count_anchor(frame, triplets, gated)
    wm.mask_stats = total
