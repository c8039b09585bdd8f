"""The protocols `drnwm eval` runs, one object each, with one signature:

    section = PROTOCOLS[name].run(run)   # run: EvalRun, what the protocols of one call share

- time (`TimeProtocol`): one-shot prediction of the frame h seconds ahead directly from the
  observations (the mode does not matter: every target is one jump);
- rollout (`RolloutProtocol`): from each case's observations, roll out to the longest horizon with
  the chosen mode (`ar` or `anchor`) and score the frames at the horizons;
- planning (`PlanningProtocol`): CEM planning with the world model (`drnwm.planning`), ATE / FDE / RPE.

Each reads its cases from the dataset's `splits/test/<index>.pkl` (`ensure_index` generates it for
a synthetic-world folder) and returns its section of results.json (`drnwm.eval.results`).
"""

from __future__ import annotations

import dataclasses
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from drnwm.data.gnm import GNMDataset
from drnwm.data.index import default_index_path, get_protocol, make_index, write_index
from drnwm.errors import ConfigError, DataError
from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.results import aggregate, unavailable
from drnwm.eval.scoring import (merge_scores, paired_vs, predictions_by_horizon, reference_predictions, score_cases,
                                summarize_scores)
from drnwm.metrics.perceptual import Unavailable
from drnwm.planning.cem import PRESETS, get_prior
from drnwm.planning.costs import pixel_mse
from drnwm.planning.evaluate import cost_section, evaluate_planning
from drnwm.rollout.api import WorldModel
from drnwm.rollout.cases import load_cases
from drnwm.rollout.rollout import build_schedule, rollout_batch
from drnwm.rollout.schedule import ModelCall, RequestSpec, Schedule
from drnwm.synthetic.ground_truth import GroundTruthGeometry
from drnwm.utils.images import to_uint8
from drnwm.utils.distributed import Ranks, concat_blocks
from drnwm.utils.io import atomic_write_bytes
from drnwm.data.fingerprint import cases_fingerprint


@dataclass
class EvalRun:
    """What the protocols of one `run_eval` call share. `notes` is the results' list of notes (the
    protocols add to it); `strips` the qualitative strips written to strips.npz (a rollout's, else
    the first time protocol's); `ranks` the torchrun processes the cases are split over (each
    protocol returns its section on rank 0 and None on the others)."""

    cfg: EvalConfig
    dataset: GNMDataset
    world_model: WorldModel
    metrics: MetricSet
    truth: GroundTruthGeometry  # the synthetic world's true depth (GT-RE, flow EPE), or none
    h_secs: list[float]         # the horizons in seconds
    h_frames: list[int]         # the same in frames at the dataset's fps
    num_context: int            # context frames fed to the world model
    name: str                   # the run's name (results.json, progress bars)
    out: Path
    notes: list[str]
    say: Callable[[str], None]
    strips: dict = field(default_factory=dict)
    ranks: Ranks = field(default_factory=Ranks)  # the processes sharing the cases (one without torchrun)


class Protocol:
    """One evaluation protocol. `name`: its name in results.json and on the command line."""

    name: str

    def check(self, cfg: EvalConfig, h_frames: list[int], fps: float) -> None:
        """Refuse (ConfigError) settings this protocol cannot run."""

    def run(self, run: EvalRun) -> dict | None:
        """-> this protocol's section of results.json (results["protocols"][name]) on rank 0, None
        on the other ranks."""
        raise NotImplementedError


def ensure_index(root: Path, protocol: str, n: int | None, seed: int = 0) -> Path:
    """splits/test/<protocol>.pkl; generated for a synthetic-world folder when missing."""
    proto = "navigation" if protocol == "planning" else protocol
    path = default_index_path(root, proto)
    if path.is_file():
        return path
    if not (root / "world.json").is_file():
        raise DataError(f"{path} is missing; real datasets need NWM's index files "
                        "(copy them from NWM's splits or run `drnwm data make-index`)")
    # Always the protocol's standard size (NWM: 500 / 150 / 100, fewer if the split is short), never
    # the size of the run that happened to ask first: `--cases N` takes the first N of this index.
    write_index(path, make_index(root, proto, n=get_protocol(proto).default_n, seed=seed))
    return path


def time_schedule(horizons: list[int], num_context: int) -> Schedule:
    """One model call: every horizon predicted in one jump from the observations."""
    obs = list(range(-num_context + 1, 1))
    sched = Schedule("time", max(horizons), num_context,
                     [ModelCall("anchor", [RequestSpec([h], list(obs), None) for h in horizons])])
    sched.validate()
    return sched


class HorizonProtocol(Protocol):
    """Predict every case's frames at the horizons, per sampling seed, and score them and the
    reference rows (copy-last, the oracle) with the same metrics (`drnwm.eval.scoring`)."""

    preferred_strips = False  # whether this protocol's strips replace another one's

    def schedule(self, cfg: EvalConfig, h_frames: list[int], num_context: int) -> Schedule:
        raise NotImplementedError

    def run(self, run: EvalRun) -> dict | None:
        """-> the section on rank 0, None on the other ranks. Each rank rolls out and scores its
        block of the cases (`Ranks.shard`); rank 0 merges the per-case values and Inception
        features and computes everything over the set (means, FID / KID, paired CIs)."""
        cfg, dataset, wm, h_frames, h_secs = run.cfg, run.dataset, run.world_model, run.h_frames, run.h_secs
        ranks = run.ranks
        root = Path(cfg.data)
        ranks.on_main(lambda: ensure_index(root, self.name, cfg.cases))  # one writer; the others read it after
        horizon = max(h_frames)
        cases = load_cases(dataset, horizon, num_context=run.num_context, index=self.name)
        if cfg.cases is not None:
            if len(cases) < cfg.cases:
                run.notes.append(f"{self.name}: {cfg.cases} cases asked, the index has {len(cases)} usable")
            cases = cases[:cfg.cases]
        if not cases:
            raise DataError(f"{self.name}: the index {default_index_path(root, self.name)} has no usable case")
        block = ranks.shard(len(cases))
        mine = cases[block]
        sched = self.schedule(cfg, h_frames, run.num_context)
        per_seed = []
        for seed in tqdm(cfg.seeds, desc=f"{run.name}: {self.name}", disable=not cfg.progress, unit="seed"):
            torch.manual_seed(seed)
            per_seed.append(rollout_batch(wm, mine, sched, seed=seed, generator=torch.Generator().manual_seed(seed))
                            if mine else [])
        run.say(f"{self.name}: scoring {len(cases)} cases x {len(cfg.seeds)} seeds at {len(h_frames)} horizons ...")
        camera = dataset.camera
        sent = {"wall_s": float(sum(r[0].wall_s for r in per_seed if r)), "model": None, "refs": {},
                "strips": None, "frames": None}
        refs = {}

        def score(preds):  # this rank's block
            return score_cases(preds, mine, h_frames, h_secs, run.metrics, run.truth, camera, cfg, self.name,
                               first_case=block.start)

        def summarize(blocks):  # every rank's blocks, on rank 0
            return summarize_scores(merge_scores(blocks), len(cases), h_frames, h_secs, run.metrics, run.truth, camera,
                                    cfg)

        if mine:
            preds = predictions_by_horizon(per_seed, h_frames)
            sent["model"] = score(preds)
            if cfg.save_frames:
                sent["frames"] = np.stack([np.stack([to_uint8(p[hf]) for hf in h_frames], axis=1) for p in preds])
            in_strips = per_seed[0][:max(0, min(cfg.n_strips, len(cases)) - block.start)]
            sent["strips"] = _predicted_u8(in_strips, h_frames) if in_strips else None
            if cfg.baselines:
                refs = reference_predictions(wm, mine, h_frames, root, dataset.image_size)
                sent["refs"] = {name: score(ref["preds"]) for name, ref in refs.items()
                                if not name.endswith("_unavailable")}
        received = ranks.gather(sent)
        if not ranks.main:
            return None
        scored = summarize([r["model"] for r in received])
        if cfg.save_frames:
            pred_u8 = np.concatenate([r["frames"] for r in received if r["frames"] is not None], axis=1)
            _save_frames(run.out / f"frames_{self.name}.npz", pred_u8, cases, h_frames, h_secs, cfg.seeds)
        section = {"perceptual": scored["perceptual"], "geometric": scored["geometric"], "n_cases": len(cases),
                   "model_wall_s": float(sum(r["wall_s"] for r in received)),
                   "cases": [[str(c.traj), int(c.time)] for c in cases], "per_case": scored["per_case"],
                   # the contents of the frames and poses just read: `eval merge` refuses seed runs on
                   # a dataset that changed in between (one regenerated in place keeps its path)
                   "data_sha256": cases_fingerprint(root, cases, horizon, run.num_context)}
        if cfg.baselines and cases:
            section["references"], section["paired"] = {}, {}
            for ref_name, ref in refs.items():
                if ref_name.endswith("_unavailable"):
                    run.notes.append(f"{self.name}: no {ref_name[:-12]} row: {ref}")
                    continue
                rs = summarize([r["refs"].get(ref_name) for r in received])
                rs["note"] = ref["note"]
                section["references"][ref_name] = rs
            if "copy_last" in section["references"]:
                section["paired"]["copy_last"] = paired_vs(scored, section["references"]["copy_last"], cfg.bootstrap)
        if self.preferred_strips or not run.strips:
            run.strips = _strips([r["strips"] for r in received if r["strips"] is not None], cases, h_frames, h_secs,
                                 cfg.n_strips)
        return section


class TimeProtocol(HorizonProtocol):
    name = "time"

    def schedule(self, cfg: EvalConfig, h_frames: list[int], num_context: int) -> Schedule:
        return time_schedule(h_frames, num_context)


class RolloutProtocol(HorizonProtocol):
    name = "rollout"
    preferred_strips = True  # a rollout's strips show its drift; a time protocol's are the fallback

    def check(self, cfg: EvalConfig, h_frames: list[int], fps: float) -> None:
        if any(h % cfg.step for h in h_frames):
            bad = [f"{float(s):g} s" for s, h in zip(cfg.horizons, h_frames) if h % cfg.step]
            raise ConfigError(f"--step {cfg.step}: the AR rollout generates every {cfg.step}th frame "
                              f"({cfg.step / fps:g} s at {fps} fps), so it has no frame at {', '.join(bad)}; "
                              "use horizons that are multiples of the step")

    def schedule(self, cfg: EvalConfig, h_frames: list[int], num_context: int) -> Schedule:
        return build_schedule(cfg.mode, max(h_frames), num_context, step=cfg.step, interval=cfg.interval,
                              chunk_context=cfg.chunk_context)

    def run(self, run: EvalRun) -> dict | None:
        section = super().run(run)
        if section is None:  # not rank 0
            return None
        section["met3r"] = {f"{h:g}": unavailable(run.metrics.met3r.reason) for h in run.h_secs if h in (1.0, 2.0, 4.0)}
        return section


class PlanningProtocol(Protocol):
    name = "planning"

    def run(self, run: EvalRun) -> dict | None:
        """CEM planning (drnwm.planning, the paper's preset: 32 samples, 4 s) towards each
        navigation_eval case's goal image, through `drnwm.planning.evaluate` (the loop `drnwm plan`
        runs); ATE / FDE / RPE in metres against the recorded path, and LPIPS between the plan's
        predicted final frame and the goal. Cost: LPIPS when its backbone is available, else pixel
        MSE (noted). Each rank plans its block of the cases; rank 0 gathers the rows and returns the
        section (None on the other ranks)."""
        cfg, dataset, wm, metrics, ranks = run.cfg, run.dataset, run.world_model, run.metrics, run.ranks
        ranks.on_main(lambda: ensure_index(dataset.root, "planning", cfg.cases))
        base = dataclasses.replace(PRESETS["paper"], rollout=cfg.mode)
        spacing = dataset.config.metric_waypoint_spacing
        cases = load_cases(dataset, base.horizon, num_context=run.num_context, index="navigation_eval")
        if cfg.cases is not None:
            cases = cases[:cfg.cases]
        mine = cases[ranks.shard(len(cases))]
        lp = metrics.lpips
        has_lpips = not isinstance(lp, Unavailable)
        cost = (lambda p, g: lp(p, g.expand_as(p))) if has_lpips else pixel_mse
        prior = get_prior(dataset.config.name, dataset)
        rows_per_seed = [evaluate_planning(wm, mine, cost, prior, spacing, dataclasses.replace(base, seed=seed),
                                           final_cost=lp if has_lpips else None, progress=cfg.progress,
                                           desc=f"planning (seed {seed})")
                         for seed in cfg.seeds]
        received = ranks.gather(rows_per_seed)
        if not ranks.main:
            return None
        per_seed = {"ate": [], "fde": [], "rpe": [], "lpips": []}
        for seed_i in range(len(cfg.seeds)):
            rows = concat_blocks([r[seed_i] for r in received])
            values = {"ate": [r["planned"]["ate_m"] for r in rows], "fde": [r["planned"]["fde_m"] for r in rows],
                      "rpe": [r["planned"].get("rpe_m", math.nan) for r in rows],
                      "lpips": [r["final_cost"] for r in rows if "final_cost" in r]}
            for k, vals in values.items():
                if vals:
                    per_seed[k].append(float(np.nanmean(vals)))
        out = {k: aggregate(v, len(cases)) for k, v in per_seed.items() if v}
        if "lpips" not in out:
            out["lpips"] = unavailable(metrics.unavailable().get("lpips", "not computed"))
        out["cost"] = "lpips" if has_lpips else "pixel_mse (LPIPS unavailable)"
        out["units"] = "metres"
        return out


def _predicted_u8(results, h_frames) -> np.ndarray:
    """Rollout results -> their frames at the horizons, uint8 (N, horizons, H, W, 3)."""
    return np.stack([to_uint8(torch.stack([r.frame(h) for h in h_frames])) for r in results])


def _strips(pred_blocks: list[np.ndarray], cases, h_frames, h_secs, n) -> dict:
    """The first n cases' strips; pred_blocks: their predicted frames (`_predicted_u8`, first seed),
    block after block."""
    n = min(n, len(cases))
    if n == 0:
        return {}
    return {**_observed_u8(cases[:n], h_frames), "pred": np.concatenate(pred_blocks)[:n],
            "horizons": np.asarray(h_secs, dtype=np.float64)}


def _observed_u8(cases, h_frames) -> dict:
    """{"obs": the last observation (N, H, W, 3), "gt": the true frames (N, horizons, H, W, 3)}, uint8."""
    return {"obs": np.stack([to_uint8(c.context[-1]) for c in cases]),
            "gt": np.stack([to_uint8(torch.stack([c.gt_frames[h - 1] for h in h_frames])) for c in cases])}


def _save_frames(path: Path, pred_u8: np.ndarray, cases, h_frames, h_secs, seeds) -> None:
    """Every predicted frame of a protocol as uint8, for looking at them or scoring them offline:
    pred (seeds, cases, horizons, H, W, 3), gt (cases, horizons, H, W, 3), obs (cases, H, W, 3) (the
    last observation), horizons (s), seeds, traj + time (the cases). Loads with np.load (no pickle)."""
    arrays = {
        "pred": pred_u8,
        **_observed_u8(cases, h_frames),
        "horizons": np.asarray(h_secs, dtype=np.float64), "seeds": np.asarray(seeds, dtype=np.int64),
        "traj": np.asarray([str(c.traj) for c in cases]), "time": np.asarray([int(c.time) for c in cases]),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (TimeProtocol(), RolloutProtocol(), PlanningProtocol())}
