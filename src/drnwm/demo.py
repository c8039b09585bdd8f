"""`drnwm demo --out DIR` (what `make demo` runs): the whole pipeline on the synthetic world.

1. Render a small held-out split of the synthetic world the shipped checkpoints were trained on
   (same world seed, new trajectories).
2. Load the shipped checkpoints (src/drnwm/assets/checkpoints/): the base world model
   `synthetic-ae-cdit-uniform-cont2` (a CDiT with the cdit recipe, autoencoder latents) rolled out
   autoregressively (NWM's way), and DR-NWM's anchor-guided rollout: with the AC-DiT fine-tuned from
   the same start at equal compute (`synthetic-ae-acdit-uniform-long`) when shipped, else with the same CDiT (the paper's Table 5 setting: AR vs anchor
   inference, same model; the report says which). Without a shipped base model (or with
   --random-weights) random-weight tiny models stand in, so the pipeline still runs end to end; the
   report then says so in its title.
3. Evaluate every metric that runs offline (PSNR, SSIM, FID, ED, SE, GT reprojection error;
   LPIPS / DreamSim / MEt3R only with local weights) over sampling seeds.
4. Write report.md + a self-contained report.html (tables, metric-vs-horizon plots, strips).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import torch

from drnwm.eval.report import build_report
from drnwm.eval.tables import inference_ablation_table
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.runner import run_eval
from drnwm.models import ACDiT, ACDiTConfig, CDiT, cdit_config, save_pretrained
from drnwm.synthetic import generate_dataset

CHECKPOINTS = Path(__file__).resolve().parent / "assets" / "checkpoints"
# both branch from the shipped synthetic-ae-cdit-uniform (the best base model) for the same wall time:
# the CDiT's continuation is the AC-DiT's equal-compute baseline (docs/training.md, "A longer AC-DiT
# branch"; chosen over session 20's -uniform / -uniform-cont pair by a criterion written down before its
# Table 1: it meets issue 14's anchor-use target at the same Table 1, docs/results.md "A longer branch")
BASELINE = "synthetic-ae-cdit-uniform-cont2"
OURS = "synthetic-ae-acdit-uniform-long"  # used when shipped; else the base CDiT runs the anchor-guided schedule


def _checkpoint_world(ckpt: Path) -> dict:
    """World settings recorded with a shipped checkpoint (data section), if any."""
    try:
        cfg = json.loads((ckpt / "config.json").read_text())
    except (OSError, ValueError):
        return {}
    found = {}

    def walk(d):
        if isinstance(d, dict):
            for k, v in d.items():
                if k in ("world_seed", "image_size", "motion_profile") and k not in found and v is not None:
                    found[k] = v
                walk(v)

    walk(cfg)
    return found


def make_random_checkpoints(out: Path, image_size: int = 64, space_to_depth: int = 4) -> tuple[Path, Path]:
    """Random-weight tiny CDiT and AC-DiT folders (pipeline checks when no trained weights exist)."""
    torch.manual_seed(0)
    latent = image_size // space_to_depth
    cfg = cdit_config("CDiT-tiny", input_size=latent, in_channels=3 * space_to_depth ** 2)
    extra = {"tokenizer": {"name": "pixel", "space_to_depth": space_to_depth}, "image_size": image_size,
             "note": "RANDOM WEIGHTS (demo pipeline check, not a trained model)"}
    cdit = CDiT(cfg)
    a = save_pretrained(cdit, out / "random-cdit", extra)
    acdit = ACDiT(ACDiTConfig(cdit=cfg))  # new branches at their init (zero gates): a CDiT until trained
    acdit.load_state_dict(cdit.state_dict(), strict=False)
    b = save_pretrained(acdit, out / "random-acdit", extra)
    return Path(a), Path(b)


def run_demo(out: str | Path, *, cases: int = 4, seeds=(0, 1), steps: int = 8, horizons=(1, 2, 4, 8, 16),
             frames: int = 72, image_size: int | None = None, world_seed: int = 0, random_weights: bool = False,
             ablation: bool = False, progress: bool = True) -> dict:
    """Run the demo into `out`; returns {"report": html path, "markdown": md path, "runs": [...], ...}."""
    t0 = time.perf_counter()
    out = Path(out)
    base, ours = CHECKPOINTS / BASELINE, CHECKPOINTS / OURS
    trained = base.is_dir() and not random_weights
    has_acdit = trained and ours.is_dir()
    if trained and not has_acdit:
        ours = base
    profile = "classic"
    if trained:
        settings = _checkpoint_world(ours)
        world_seed = int(settings.get("world_seed", world_seed))
        size = image_size or settings.get("image_size", 64)
        size = int(size[0] if isinstance(size, (list, tuple)) else size)
        profile = settings.get("motion_profile", profile)
    else:
        size = image_size or 64
        base, ours = make_random_checkpoints(out / "checkpoints", size)
        has_acdit = True
    max_h = max(horizons)
    frames = max(frames, int(round(max_h * 4)) + 5)
    data = out / "data"
    stages: dict[str, float] = {}  # wall seconds per stage, printed by `drnwm demo` (where the time goes)
    t_stage = time.perf_counter()
    if not (data / "camera.json").is_file():
        # New trajectories (seed) in the training world (world_seed): a held-out split.
        generate_dataset(data, trajectories=max(cases, 1) + 1, frames=frames, size=size, seed=world_seed + 1000,
                         world_seed=world_seed, test_fraction=0.99, progress=progress, profile=profile)
    metrics = MetricSet()
    common = dict(data=str(data), cases=cases, seeds=list(seeds), steps=steps, horizons=list(horizons),
                  protocols=["rollout"], progress=progress, n_strips=3)
    stages["world"] = time.perf_counter() - t_stage

    def timed(stage: str, cfg: EvalConfig) -> dict:
        t = time.perf_counter()
        res = run_eval(cfg, metrics)
        stages[stage] = time.perf_counter() - t
        return res

    runs = [
        timed("NWM AR", EvalConfig(checkpoint=str(base), out=str(out / "runs" / "nwm-ar"), mode="ar",
                                   name="NWM (CDiT, AR)", **common)),
        timed("DR-NWM anchor", EvalConfig(
            checkpoint=str(ours), out=str(out / "runs" / "drnwm-anchor"), mode="anchor",
            name="DR-NWM (AC-DiT, anchor)" if has_acdit else "anchor-guided (same CDiT)", **common)),
    ]
    extra = []
    if ablation:
        same = timed("AC-DiT AR", EvalConfig(checkpoint=str(ours), out=str(out / "runs" / "acdit-ar"), mode="ar",
                                             name="AC-DiT, AR", **common))
        extra.append(inference_ablation_table([same, runs[1]]))
    kind = ("shipped checkpoints" + ("" if has_acdit else " (no AC-DiT shipped yet: the anchor-guided row runs the "
                                      "same base CDiT, one-shot anchors then chunk frames without a future anchor)"))
    kind = kind if trained else "RANDOM-WEIGHT tiny models (no trained checkpoints found)"
    intro = (f"Synthetic world (world seed {world_seed}), held-out trajectories, {size}x{size} px; "
             f"{kind}; {len(seeds)} sampling seeds, "
             f"{runs[0]['protocols']['rollout']['n_cases']} cases, DDIM {steps} steps. "
             f"Gain (%) compares DR-NWM with the NWM baseline.")
    gating = runs[1].get("mask_gating")  # the anchor run's epipolar masks (None: the model uses none)
    intro += f" Epipolar masks: {gating['note'] if gating else 'not used by this model'}."
    t_stage = time.perf_counter()
    rep = build_report(runs, out / "report", title="drnwm demo: NWM vs DR-NWM on the synthetic world",
                       extra_tables=extra, intro=intro)
    stages["report"] = time.perf_counter() - t_stage
    return {"report": rep["html"], "markdown": rep["markdown"], "runs": runs, "trained": trained,
            "plots": rep["plots"], "strips": rep["strips"], "tables": rep["tables"],
            "wall_s": time.perf_counter() - t0, "stages_s": stages}


def main(out: Optional[str] = None) -> None:  # pragma: no cover - convenience
    print(run_demo(out or "outputs/demo")["report"])
