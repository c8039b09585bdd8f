"""`drnwm ablate`: the paper's Table 5 (AR vs anchor-guided inference, same model) and Table 6
(AC-DiT components: future anchor / epipolar mask / chunk attention, at several anchor intervals).

At this scale the components are switched off at INFERENCE on one trained AC-DiT (its config
flags; `drnwm.rollout.factory.load_world_model(use_future=, use_mask=, use_chunk_attn=)`); the paper's variants may have been trained separately.
Table 6 reads the Sampson error at the first horizon (1 s) for each interval Int. = frames between
anchors (I - 1 with anchor interval I frames: Int. 3 / 2 / 1 = I 4 / 3 / 2) and averages LPIPS /
FID over every horizon at the default interval, as the paper's numbers do (its Int. = 3 row equals
its Table 1 value at 1 s; its averages equal the mean of Table 1's five horizons).
"""

from __future__ import annotations

from pathlib import Path

from drnwm.data.gnm import GNMDataset
from drnwm.eval.report import build_report
from drnwm.eval.tables import Table, component_ablation_table, inference_ablation_table
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.runner import run_eval
from drnwm.rollout.model import DEFAULT_DEVICE, DEFAULT_SAMPLER, DEFAULT_STEPS
from drnwm.utils.distributed import ranks

# (future anchor, epipolar mask, chunk attention): the paper's five rows.
VARIANTS = [(False, False, False), (True, True, False), (False, True, True), (True, False, True), (True, True, True)]


def run_ablation(checkpoint: str, data: str, out: str | Path, *, tables=("5", "6"), cases: int | None = None,
                 seeds=(0, 1, 2), steps: int = DEFAULT_STEPS, sampler: str = DEFAULT_SAMPLER,
                 horizons=(1, 2, 4, 8, 16), intervals=(4, 3, 2), default_interval: int = 4,
                 lpips_backbone: str | None = None, metrics: MetricSet | None = None, device: str = DEFAULT_DEVICE,
                 progress: bool = True, vae_path: str | None = None, fast: bool = False, compile: bool = False,
                 ar_steps=(1, 4)) -> dict:
    """Tables 5 and 6 of `checkpoint`. Table 5 has one AR row per step in `ar_steps` (NWM's two
    protocols: step 1 = 4 fps, step 4 = 1 fps at 4 Hz data) beside the anchor-guided row. Under
    torchrun each run splits its cases over the ranks (`run_eval`); only rank 0 writes the report
    ("report" and "markdown" are None on the other ranks)."""
    out = Path(out)
    main = ranks(device).main  # first: the process group and the threads per rank, before any model
    metrics = metrics or MetricSet(lpips_backbone, device=device)
    common = dict(checkpoint=str(checkpoint), data=str(data), cases=cases, seeds=list(seeds), steps=steps,
                  sampler=sampler, protocols=["rollout"], device=device, progress=progress, n_strips=2,
                  vae_path=vae_path, fast=fast, compile=compile)
    extra: list[Table] = []
    runs5 = []
    if "5" in tables:
        fps = GNMDataset(data).config.fps
        for step in ar_steps:
            runs5.append(run_eval(EvalConfig(out=str(out / "table5" / f"ar-step{step}"), mode="ar", step=step,
                                             name=f"AR ({fps / step:g} fps)", horizons=list(horizons),
                                             interval=default_interval, **common), metrics))
        runs5.append(run_eval(EvalConfig(out=str(out / "table5" / "anchor"), mode="anchor", name="Ours (anchor)",
                                         horizons=list(horizons), interval=default_interval, **common), metrics))
        extra.append(inference_ablation_table(runs5))
    variants = []
    if "6" in tables:
        first = [min(horizons)]
        for fut, mask, chunk in VARIANTS:
            tag = f"f{int(fut)}m{int(mask)}c{int(chunk)}"
            by_interval = {}
            for interval in intervals:
                hs = list(horizons) if interval == default_interval else first
                res = run_eval(EvalConfig(out=str(out / "table6" / tag / f"I{interval}"), mode="anchor",
                                          name=f"{tag} I={interval}", horizons=hs, interval=interval,
                                          use_future=fut, use_mask=mask, use_chunk_attn=chunk, **common), metrics)
                by_interval[str(interval - 1)] = res
            variants.append({"future": fut, "mask": mask, "chunk": chunk, "by_interval": by_interval,
                             "default_interval": default_interval - 1})
        t6 = component_ablation_table(variants, se_horizon=f"{min(horizons):g}")
        for v in variants:  # the masks' gated share, per variant (at the default interval)
            g = v["by_interval"][str(v["default_interval"])].get("mask_gating")
            if g is not None:
                t6.notes.append(f"future={int(v['future'])} mask={int(v['mask'])} chunk={int(v['chunk'])}: {g['note']}")
        t6.notes.append("Components switched off at inference on one AC-DiT checkpoint. Without a future anchor "
                        "the chunk frames are generated one-shot from the past context, so the mask-without-future "
                        "row uses no mask in this build (line-variant masks are not wired into inference).")
        extra.append(t6)
    if not main:
        return {"report": None, "markdown": None, "table5": runs5, "table6": variants, "tables": extra}
    rep = build_report(runs5, out / "report", title="drnwm ablations (Tables 5 and 6)", extra_tables=extra)
    return {"report": rep["html"], "markdown": rep["markdown"], "table5": runs5, "table6": variants,
            "tables": extra}
