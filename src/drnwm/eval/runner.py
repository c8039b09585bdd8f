"""`drnwm eval`: run NWM's evaluation protocols with a world model and write results.json.

Protocols (the dataset's `splits/test/{time,rollout,navigation_eval}.pkl`; for a synthetic-world
folder they are generated with `drnwm.data.index.make_index` when missing):
- rollout: from each case's 4 observations, roll out to the longest horizon with the chosen mode
  (`ar` = NWM's autoregressive rollout, `anchor` = DR-NWM's anchor-guided rollout) and score the
  frames at 1/2/4/8/16 s.
- time: one-shot prediction of the frame h seconds ahead directly from the observations (the
  mode does not matter: every target is one jump).
- planning: CEM planning with the world model (`drnwm.planning`), ATE / FDE / RPE.
Per sampling seed every metric is computed over all cases; results report mean and std over seeds.

Beside the model, each time / rollout section scores reference rows through the SAME tokenizer
and metrics (`reference_predictions`): copy-last (the last context frame for every horizon) and,
on the synthetic world, the oracle (the frame rendered at the commanded pose). Per-case values
(cases x seeds) of every paired metric are stored, and the model's paired difference to copy-last
gets a bootstrap 95 % CI over cases and a win rate (`drnwm.eval.stats`). On the synthetic world a
dense geometric metric is added: Farneback flow from the last real frame to the prediction vs the
exact flow from true depth and the commanded pose (`drnwm.eval.flow`).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import io
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from drnwm.data.fingerprint import content_fingerprint
from drnwm.data.gnm import GNMDataset
from drnwm.data.index import default_index_path, get_protocol, make_index, write_index
from drnwm.errors import ConfigError, DataError
from drnwm.eval import drift
from drnwm.eval.flow import flow_error
from drnwm.eval.results import METRICS, SCHEMA, aggregate, save_results, unavailable
from drnwm.eval.stats import N_RESAMPLES, paired_difference
from drnwm.matching.sift import SiftMatcher
from drnwm.metrics.perceptual import (FID_MIN_SAMPLES, PSNR_CAP_DB, DreamSimMetric, InceptionFeatures, LPIPSMetric,
                                   Unavailable, feature_distance, frechet_distance, kernel_inception_distance,
                                   map_distance, psnr, ssim, try_build)
from drnwm.planning.cem import PRESETS, get_prior
from drnwm.planning.costs import pixel_mse
from drnwm.planning.evaluate import evaluate_planning
from drnwm.rollout.cases import load_cases
from drnwm.rollout.composite import AnchorSplitWorldModel
from drnwm.rollout.factory import DEFAULT_MODE, CopyLastWorldModel  # noqa: F401 - CopyLastWorldModel: old imports
from drnwm.rollout.factory import context_frames
from drnwm.rollout.factory import load_world_model as load_any
from drnwm.rollout.inference_masks import mask_gating, reset_gate_stats
from drnwm.rollout.oracle import OracleWorldModel
from drnwm.rollout.rollout import build_schedule, rollout_batch
from drnwm.rollout.schedule import ModelCall, RequestSpec, Schedule
from drnwm.synthetic import World
from drnwm.synthetic.geometry import ExactCorrespondences
from drnwm.utils.io import atomic_write_bytes
from drnwm.utils.outputs import cases_fingerprint
from drnwm.utils.provenance import code_version

PROTOCOL_INDEX = {"rollout": "rollout", "time": "time", "planning": "navigation_eval"}


@dataclass
class EvalConfig:
    checkpoint: str  # checkpoint folder (save_pretrained layout) or "oracle"
    data: str
    out: str
    protocols: list[str] = field(default_factory=lambda: ["rollout"])
    mode: str = DEFAULT_MODE
    cases: int | None = None
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    steps: int = 50
    sampler: str = "ddim"
    horizons: list[float] = field(default_factory=lambda: [1, 2, 4, 8, 16])
    interval: int = 4
    # AR rollout (rollout protocol, --mode ar): frames between consecutive targets. NWM evaluates
    # two AR protocols: step 1 (one call per frame, 4 fps at 4 Hz data) and step 4 (one call per
    # second, 1 fps); the 1 fps rollout makes 4x fewer calls and drifts less at long horizons.
    step: int = 1
    chunk_context: str = "rolling"
    name: str | None = None
    lpips_backbone: str | None = None
    lpips_random: bool = False  # tests only: LPIPS with a random backbone (not LPIPS)
    dreamsim_dir: str | None = None
    fid: bool = True
    geometric: bool = True
    n_strips: int = 3
    save_frames: bool = False  # also write every case's predicted frames (frames_<protocol>.npz)
    baselines: bool = True  # copy-last (+ oracle on the synthetic world) rows through the same tokenizer
    flow: bool = True       # dense flow EPE vs the exact flow (synthetic world)
    bootstrap: int = N_RESAMPLES  # resamples of the paired bootstrap CIs
    device: str = "cpu"
    max_batch: int | None = None
    fast: bool = False     # bf16 fast inference path (drnwm.fastpath)
    compile: bool = False  # fast path + torch.compile
    vae_path: str | None = None  # local SD-VAE folder for an sd-vae checkpoint (overrides its config's path)
    # AC-DiT component switches at inference (Table 6); None = as trained.
    use_future: bool | None = None
    use_mask: bool | None = None
    use_chunk_attn: bool | None = None
    # diagnostic: another world model makes the anchors (requests without a future anchor), the
    # checkpoint fills the chunks (drnwm.rollout.composite); None = the checkpoint does both
    anchor_checkpoint: str | None = None
    # where the epipolar masks' p-f correspondences come from: "matcher" (the checkpoint's matcher on
    # the frames, paper-like) | "exact" (the synthetic world's depth: privileged, an upper bound)
    mask_correspondences: str = "matcher"
    progress: bool = True


class MetricSet:
    """The metrics that can run here, built once (weights loaded once) and shared across runs."""

    def __init__(self, lpips_backbone=None, lpips_random=False, dreamsim_dir=None, fid=True, device="cpu"):
        self.lpips = try_build(LPIPSMetric, lpips_backbone, random_backbone=lpips_random, device=device)
        self.dreamsim = try_build(DreamSimMetric, dreamsim_dir, device=device)
        self.inception = try_build(InceptionFeatures, device=device) if fid else Unavailable("disabled (--no-fid)")
        self.met3r = Unavailable(_met3r_reason())
        self._gt_feats: dict = {}

    def unavailable(self) -> dict[str, str]:
        out = {}
        for name in ("lpips", "dreamsim", "met3r"):
            m = getattr(self, name)
            if isinstance(m, Unavailable):
                out[name] = m.reason
        if isinstance(self.inception, Unavailable):
            for name in ("fid", "kid", "incep_pool", "incep_mixed"):
                out[name] = self.inception.reason
        if isinstance(self.lpips, LPIPSMetric) and self.lpips.random_backbone:
            out["lpips_note"] = "LPIPS computed with a RANDOM AlexNet backbone (pipeline test, not LPIPS)"
        return out

    def per_frame(self, pred: torch.Tensor, gt: torch.Tensor) -> dict[str, np.ndarray]:
        out = {"psnr": psnr(pred, gt).numpy(), "ssim": ssim(pred, gt).numpy()}
        if not isinstance(self.lpips, Unavailable):
            out["lpips"] = self.lpips(pred, gt).numpy()
        if not isinstance(self.dreamsim, Unavailable):
            out["dreamsim"] = self.dreamsim(pred, gt).numpy()
        return out

    def features(self, images: torch.Tensor, key=None) -> dict | None:
        """Inception pool3 features + the Mixed_6e map (`InceptionFeatures.extract`), cached by key."""
        if isinstance(self.inception, Unavailable):
            return None
        if key is not None and key in self._gt_feats:
            return self._gt_feats[key]
        f = self.inception.extract(images)
        if key is not None:
            self._gt_feats[key] = f
        return f

    def inception_metrics(self, pred: torch.Tensor, gt: torch.Tensor, gt_key=None) -> tuple[dict, dict]:
        """-> (paired per frame {"incep_pool": (B,), "incep_mixed": (B,)}, set {"fid", "kid", ...});
        ({}, {}) when the Inception is unavailable."""
        fg = self.features(gt, gt_key)
        if fg is None:
            return {}, {}
        fp = self.inception.extract(pred)
        paired = {"incep_pool": feature_distance(fp["pool"], fg["pool"])}
        if "mixed_7" in fp and "mixed_7" in fg:
            paired["incep_mixed"] = map_distance(fp["mixed_7"], fg["mixed_7"])
        sets = {}
        if pred.shape[0] >= 2:
            sets["fid"] = frechet_distance(fp["pool"], fg["pool"])
            k = kernel_inception_distance(fp["pool"], fg["pool"])
            sets["kid"] = k["kid"]
            sets["kid_subset_std"] = k["kid_subset_std"]
            sets["kid_subset_size"] = k["subset_size"]
        return paired, sets


def _met3r_reason() -> str:
    if importlib.util.find_spec("met3r") is None:
        return ("MEt3R needs the `met3r` package and DUSt3R weights (pip install met3r per its README, "
                "weights from a local folder); not installed here")
    return "MEt3R package found but no local DUSt3R weights adapter is configured in this build"


# --------------------------------------------------------------------------- setup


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


def load_world_model(cfg: EvalConfig, dataset, camera=None):
    """The world model named by cfg.checkpoint ('oracle', 'copy-last' or a checkpoint folder), with
    cfg's AC-DiT switches: `drnwm.rollout.factory.load_world_model` (the one factory).
    `camera` is the dataset's (kept for old callers). With cfg.anchor_checkpoint the anchors come
    from that world model (the switches apply to the chunk model only)."""
    wm = load_any(cfg.checkpoint, dataset, sampler=cfg.sampler, steps=cfg.steps, device=cfg.device,
                  max_batch=cfg.max_batch, fast=cfg.fast, compile=cfg.compile, vae_path=cfg.vae_path,
                  use_future=cfg.use_future, use_mask=cfg.use_mask, use_chunk_attn=cfg.use_chunk_attn)
    if cfg.mask_correspondences == "exact":
        if not hasattr(wm, "use_exact_correspondences"):
            raise ConfigError(f"--mask-correspondences exact needs a trained AC-DiT with masks, not {cfg.checkpoint}")
        if not (Path(cfg.data) / "world.json").is_file():
            raise ConfigError("--mask-correspondences exact needs a synthetic-world dataset (world.json): it reads "
                              "the world's depth")
        wm.use_exact_correspondences(ExactCorrespondences(cfg.data, camera=dataset.camera))
    elif cfg.mask_correspondences != "matcher":
        raise ConfigError(f"--mask-correspondences must be matcher or exact, got {cfg.mask_correspondences!r}")
    if not cfg.anchor_checkpoint:
        return wm
    anchors = load_any(cfg.anchor_checkpoint, dataset, sampler=cfg.sampler, steps=cfg.steps, device=cfg.device,
                       max_batch=cfg.max_batch, fast=cfg.fast, compile=cfg.compile, vae_path=cfg.vae_path)
    return AnchorSplitWorldModel(anchors, wm, anchor_name=Path(cfg.anchor_checkpoint).name,
                                 chunk_name=Path(cfg.checkpoint).name)


def _to_u8(x: torch.Tensor) -> np.ndarray:
    return ((x.float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).movedim(-3, -1).cpu().numpy()


class _GroundTruthGeometry:
    """True depth of the synthetic world at any pose (cached), or None for real datasets."""

    def __init__(self, root: Path, camera):
        self.world = None
        self.camera = camera
        self._cache: dict = {}
        self.reason = "ground-truth geometry needs a synthetic-world dataset (world.json + camera)"
        if camera is not None and (root / "world.json").is_file():
            try:
                self.world = World.load(root)
                self.reason = ""
            except Exception as e:  # noqa: BLE001 - reported, never fatal
                self.reason = f"could not load the synthetic world: {e}"

    def depth(self, pose: torch.Tensor) -> torch.Tensor:
        key = tuple(round(float(v), 9) for v in pose)
        if key not in self._cache:
            _, d = self.world.render(pose.double().numpy(), self.camera)
            self._cache[key] = torch.from_numpy(np.asarray(d, dtype=np.float32))
        return self._cache[key]


# --------------------------------------------------------------------------- protocols


def _time_schedule(horizons: list[int], num_context: int):
    obs = list(range(-num_context + 1, 1))
    sched = Schedule("time", max(horizons), num_context,
                     [ModelCall("anchor", [RequestSpec([h], list(obs), None) for h in horizons])])
    sched.validate()
    return sched


PERCEPTUAL_PAIRED = ("psnr", "ssim", "lpips", "dreamsim", "incep_pool", "incep_mixed")
GEOMETRIC_KEYS = ("ed", "se", "gt_reproj", "flow_epe")
FID_FEW = (f"too few samples for FID (N={{n}} < {FID_MIN_SAMPLES} per set: the 2048-d covariances are rank-deficient "
           "and FID is biased upwards); compare FIDs only at equal N and read KID")


def _score_predictions(preds_per_seed: list[dict], cases, h_frames, h_secs, metrics: MetricSet, gtg, camera,
                       cfg, tag) -> dict:
    """Score predictions against the cases' ground truth.

    preds_per_seed: one {frame offset: (N, 3, H, W)} per sampling seed (one entry for a
    deterministic reference row). -> {"perceptual": {h: {metric: M}}, "geometric": {h: {metric: M}},
    "per_case": {h: {metric: [[value per seed] per case]}}}. Set metrics (FID, KID) are per seed
    only; every other metric is also kept per case for the paired statistics.
    """
    perceptual, geometric, per_case = {}, {}, {}
    matcher = None
    n_frames = len(cases)
    n_seeds = len(preds_per_seed)
    for hf, hs in zip(h_frames, h_secs):
        per_seed: dict[str, list[float]] = {}
        cells: dict[str, np.ndarray] = {}
        extra: dict[str, list] = {}

        def put(name, seed_i, values):
            v = np.asarray(values, dtype=np.float64).reshape(-1)
            cells.setdefault(name, np.full((n_frames, n_seeds), np.nan))[:, seed_i] = v
            per_seed.setdefault(name, []).append(float(np.nanmean(v)) if np.isfinite(v).any() else math.nan)

        gt = torch.stack([c.gt_frames[hf - 1] for c in cases])
        for seed_i, preds in enumerate(preds_per_seed):
            pred = preds[hf]
            for k, v in metrics.per_frame(pred, gt).items():
                put(k, seed_i, v)
            paired, sets = metrics.inception_metrics(pred, gt, gt_key=(tag, hf, n_frames))
            for k, v in paired.items():
                put(k, seed_i, v)
            for k in ("fid", "kid"):
                if k in sets:
                    per_seed.setdefault(k, []).append(sets[k])
            if "kid" in sets:
                extra.setdefault("kid_subset_std", []).append(sets["kid_subset_std"])
                extra.setdefault("kid_subset_size", []).append(sets["kid_subset_size"])
            if cfg.geometric and camera is not None:
                if matcher is None:
                    matcher = SiftMatcher()
                eds, ses, res = [], [], []
                for c, p in tqdm(list(zip(cases, pred)), desc=f"{tag} {hs:g} s: geometric metrics", unit="case",
                                 disable=not cfg.progress, leave=False):
                    mt = drift.match_upscaled(matcher, c.context[-1], p)
                    e = drift.epipolar_errors(c.context[-1], p, c.pose_at(0), c.pose_at(hf), camera, matches=mt)
                    eds.append(e["ed"])
                    ses.append(e["se"])
                    if gtg.world is not None:
                        g = drift.gt_reprojection_error(c.context[-1], gtg.depth(c.pose_at(0)), p, c.pose_at(0),
                                                        c.pose_at(hf), camera, gtg.depth(c.pose_at(hf)), matches=mt)
                        res.append(g["gt_reproj"])
                put("ed", seed_i, eds)
                put("se", seed_i, ses)
                if gtg.world is not None:
                    put("gt_reproj", seed_i, res)
            if cfg.flow and camera is not None and gtg.world is not None:
                put("flow_epe", seed_i, [flow_error(c.context[-1], p, gtg.depth(c.pose_at(0)), c.pose_at(0),
                                                    c.pose_at(hf), camera, gtg.depth(c.pose_at(hf)))["flow_epe"]
                                         for c, p in zip(cases, pred)])
        key = f"{hs:g}"
        perceptual[key] = {k: aggregate(v, n_frames) for k, v in per_seed.items() if k not in GEOMETRIC_KEYS}
        if "fid" in perceptual[key]:
            if n_frames < 2:
                perceptual[key]["fid"] = unavailable(f"FID needs at least 2 cases per horizon, got {n_frames}")
                perceptual[key].pop("kid", None)
            elif n_frames < FID_MIN_SAMPLES:
                perceptual[key]["fid"]["warning"] = FID_FEW.format(n=n_frames)
        if "kid" in perceptual[key]:
            perceptual[key]["kid"].update({"subset_std": extra.get("kid_subset_std", []),
                                           "subset_size": (extra.get("kid_subset_size") or [None])[0]})
        for name in ("lpips", "dreamsim", "fid", "kid", "incep_pool", "incep_mixed"):
            if name not in perceptual[key]:
                perceptual[key][name] = unavailable(metrics.unavailable().get(name, "not computed"))
        geo = {k: aggregate(v, n_frames) for k, v in per_seed.items() if k in GEOMETRIC_KEYS}
        if cfg.geometric and camera is None:
            geo.update({"ed": unavailable("no camera for this dataset"), "se": unavailable("no camera for this dataset")})
        if cfg.geometric and camera is not None and gtg.world is None:
            geo["gt_reproj"] = unavailable(gtg.reason)
        if cfg.flow and (camera is None or gtg.world is None):
            geo["flow_epe"] = unavailable(gtg.reason if camera is not None else "no camera for this dataset")
        geometric[key] = geo
        per_case[key] = {k: v.tolist() for k, v in cells.items()}
    return {"perceptual": perceptual, "geometric": geometric, "per_case": per_case}


def _predictions(results_per_seed, h_frames) -> list[dict]:
    return [{hf: torch.stack([r.frame(hf) for r in results]) for hf in h_frames} for results in results_per_seed]


def tokenizer_roundtrip(wm, images: torch.Tensor, batch: int = 32) -> tuple[torch.Tensor, str]:
    """`images` through the world model's tokenizer (encode, then decode; deterministic: the
    posterior mean for a VAE), or unchanged when it has none. -> (images, description)."""
    tok = getattr(wm, "tokenizer", None)
    if tok is None:
        return images, "as is (the world model has no tokenizer)"
    device = getattr(wm, "device", torch.device("cpu"))
    dtype = getattr(wm, "dtype", torch.float32)
    out = []
    with torch.no_grad():
        for i in range(0, images.shape[0], batch):
            lat = tok.encode(images[i:i + batch].to(device, dtype))
            out.append(tok.decode(lat).float().cpu().clamp(-1, 1))
    return torch.cat(out) if out else images, f"through the model's tokenizer ({getattr(tok, 'name', type(tok).__name__)}: encode + decode)"


def reference_predictions(wm, cases, h_frames, root: Path, image_size: int) -> dict:
    """The reference rows scored beside the model, each through the model's tokenizer:
    - copy_last: the last context frame, for every horizon (prediction = no motion at all);
    - oracle (synthetic world only): the world rendered at the commanded pose (the best any model
      can do through this tokenizer: its reconstruction bound).
    -> {name: {"preds": [{frame offset: (N, 3, H, W)}], "note": str}}."""
    out = {}
    last, how = tokenizer_roundtrip(wm, torch.stack([c.context[-1] for c in cases]))
    out["copy_last"] = {"preds": [{hf: last for hf in h_frames}],
                        "note": f"copy-last: the last context frame {how}, for every horizon"}
    if (Path(root) / "world.json").is_file():
        try:
            oracle = OracleWorldModel.from_dir(root, image_size)
        except Exception as e:  # noqa: BLE001 - the oracle row is optional; say why it is missing
            out["oracle_unavailable"] = str(e)
        else:
            preds = {}
            for hf in h_frames:
                frames = oracle.render(torch.stack([c.pose_at(hf) for c in cases]).double()).float()
                preds[hf], _ = tokenizer_roundtrip(wm, frames)
            out["oracle"] = {"preds": [preds], "note": f"oracle: the world rendered at the commanded pose {how}"}
    return out


def paired_vs(model: dict, ref: dict, n_resamples: int = N_RESAMPLES) -> dict:
    """{h: {metric: paired_difference(model, ref)}} over every per-case metric both rows have."""
    out = {}
    for h, mets in model.get("per_case", {}).items():
        rh = ref.get("per_case", {}).get(h, {})
        row = {}
        for m, vals in mets.items():
            if m in rh and len(vals) == len(rh[m]) and len(vals) >= 2:
                row[m] = paired_difference(vals, rh[m], METRICS[m][1], n_resamples=n_resamples)
        out[h] = row
    return out


def _strips(results, cases, h_frames, h_secs, n) -> dict:
    n = min(n, len(cases))
    if n == 0:
        return {}
    return {**_observed_u8(cases[:n], h_frames),
            "pred": np.stack([_to_u8(torch.stack([r.frame(h) for h in h_frames])) for r in results[:n]]),
            "horizons": np.asarray(h_secs, dtype=np.float64)}


def _observed_u8(cases, h_frames) -> dict:
    """{"obs": the last observation (N, H, W, 3), "gt": the true frames (N, horizons, H, W, 3)}, uint8."""
    return {"obs": np.stack([_to_u8(c.context[-1]) for c in cases]),
            "gt": np.stack([_to_u8(torch.stack([c.gt_frames[h - 1] for h in h_frames])) for c in cases])}


def _save_frames(path: Path, preds: list[dict], cases, h_frames, h_secs, seeds) -> None:
    """Every predicted frame of a protocol as uint8, for looking at them or scoring them offline:
    pred (seeds, cases, horizons, H, W, 3), gt (cases, horizons, H, W, 3), obs (cases, H, W, 3) (the
    last observation), horizons (s), seeds, traj + time (the cases). Loads with np.load (no pickle)."""
    arrays = {
        "pred": np.stack([np.stack([_to_u8(p[hf]) for hf in h_frames], axis=1) for p in preds]),
        **_observed_u8(cases, h_frames),
        "horizons": np.asarray(h_secs, dtype=np.float64), "seeds": np.asarray(seeds, dtype=np.int64),
        "traj": np.asarray([str(c.traj) for c in cases]), "time": np.asarray([int(c.time) for c in cases]),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def ar_label(step: int, fps: float) -> str:
    """'ar 4 fps' / 'ar 1 fps': the AR protocol named as NWM names it (calls per second)."""
    return f"ar {fps / step:g} fps"


def run_eval(cfg: EvalConfig, metrics: MetricSet | None = None, world_model=None) -> dict:
    """Run cfg.protocols and write `cfg.out/results.json` (+ strips.npz). Returns the results dict."""
    t_start = time.perf_counter()
    if cfg.mode not in ("ar", "anchor"):
        raise ConfigError(f"--mode must be ar or anchor, got {cfg.mode!r}")
    for p in cfg.protocols:
        if p not in PROTOCOL_INDEX:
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
    out.mkdir(parents=True, exist_ok=True)
    say = tqdm.write if cfg.progress else (lambda _msg: None)
    if metrics is None:
        say("loading the metrics (LPIPS, DreamSim, FID Inception where available) ...")
        metrics = MetricSet(cfg.lpips_backbone, cfg.lpips_random, cfg.dreamsim_dir, cfg.fid, cfg.device)
    if world_model is None:
        say(f"loading the world model {cfg.checkpoint} ...")
    wm = world_model or load_world_model(cfg, dataset, camera)
    reset_gate_stats(wm)  # count this run's gated mask triplets only
    gtg = _GroundTruthGeometry(root, camera)
    h_secs = [float(h) for h in cfg.horizons]
    h_frames = [int(round(h * fps)) for h in h_secs]
    if any(h < 1 for h in h_frames):
        raise ConfigError(f"horizons {cfg.horizons} s must each be at least one frame at {fps} fps")
    if "rollout" in cfg.protocols and any(h % cfg.step for h in h_frames):
        bad = [f"{s:g} s" for s, h in zip(h_secs, h_frames) if h % cfg.step]
        raise ConfigError(f"--step {cfg.step}: the AR rollout generates every {cfg.step}th frame "
                          f"({cfg.step / fps:g} s at {fps} fps), so it has no frame at {', '.join(bad)}; "
                          "use horizons that are multiples of the step")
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
    strips = {}
    n_ctx = context_frames(wm, dataset)  # the model's own context size (oracle / copy-last: the dataset's)
    for protocol in cfg.protocols:
        if protocol == "planning":
            results["protocols"]["planning"] = _run_planning(cfg, dataset, wm, metrics)
            continue
        ensure_index(root, protocol, cfg.cases)
        horizon = max(h_frames)
        cases = load_cases(dataset, horizon, num_context=n_ctx, index=PROTOCOL_INDEX[protocol])
        if cfg.cases is not None:
            if len(cases) < cfg.cases:
                results["notes"].append(f"{protocol}: {cfg.cases} cases asked, the index has {len(cases)} usable")
            cases = cases[:cfg.cases]
        # the contents of the frames and poses just read: `eval merge` refuses seed runs on a dataset
        # that changed in between (one regenerated in place keeps its path)
        data_sha256 = cases_fingerprint(root, cases, horizon, n_ctx)
        if protocol == "rollout":
            sched = build_schedule(cfg.mode, horizon, n_ctx, step=cfg.step, interval=cfg.interval,
                                   chunk_context=cfg.chunk_context)
        else:
            sched = _time_schedule(h_frames, n_ctx)
        per_seed = []
        for seed in tqdm(cfg.seeds, desc=f"{name}: {protocol}", disable=not cfg.progress, unit="seed"):
            torch.manual_seed(seed)
            per_seed.append(rollout_batch(wm, cases, sched, seed=seed, generator=torch.Generator().manual_seed(seed)))
        say(f"{protocol}: scoring {len(cases)} cases x {len(cfg.seeds)} seeds at {len(h_frames)} horizons ...")
        preds = _predictions(per_seed, h_frames)
        if cfg.save_frames:
            _save_frames(out / f"frames_{protocol}.npz", preds, cases, h_frames, h_secs, cfg.seeds)
        scored = _score_predictions(preds, cases, h_frames, h_secs, metrics, gtg, camera, cfg, protocol)
        section = {"perceptual": scored["perceptual"], "geometric": scored["geometric"], "n_cases": len(cases),
                   "model_wall_s": float(sum(r[0].wall_s for r in per_seed if r)),
                   "cases": [[str(c.traj), int(c.time)] for c in cases], "per_case": scored["per_case"],
                   "data_sha256": data_sha256}
        if cfg.baselines and cases:
            refs = reference_predictions(wm, cases, h_frames, root, dataset.image_size)
            section["references"], section["paired"] = {}, {}
            for ref_name, ref in refs.items():
                if ref_name.endswith("_unavailable"):
                    results["notes"].append(f"{protocol}: no {ref_name[:-12]} row: {ref}")
                    continue
                rs = _score_predictions(ref["preds"], cases, h_frames, h_secs, metrics, gtg, camera, cfg,
                                        protocol)
                rs["note"] = ref["note"]
                section["references"][ref_name] = rs
            if "copy_last" in section["references"]:
                section["paired"]["copy_last"] = paired_vs(scored, section["references"]["copy_last"], cfg.bootstrap)
        if protocol == "rollout":
            section["met3r"] = {f"{h:g}": unavailable(metrics.met3r.reason) for h in h_secs if h in (1.0, 2.0, 4.0)}
            strips = _strips(per_seed[0], cases, h_frames, h_secs, cfg.n_strips)
        elif not strips:
            strips = _strips(per_seed[0], cases, h_frames, h_secs, cfg.n_strips)
        results["protocols"][protocol] = section
    gating = mask_gating(wm)  # None when the world model uses no masks
    if gating is not None:
        results["mask_gating"] = gating
        results["notes"] = [n for n in results["notes"] if not n.startswith("masks requested")] + [gating["note"]]
        if gating["warn"]:
            say(f"warning: {gating['note']}")
    results["unavailable"] = metrics.unavailable()
    results["psnr_cap_db"] = PSNR_CAP_DB
    results["wall_s"] = time.perf_counter() - t_start
    if strips:
        buf = io.BytesIO()
        np.savez_compressed(buf, **strips)
        atomic_write_bytes(out / "strips.npz", buf.getvalue())
    save_results(out / "results.json", results)
    results["_path"] = str(out / "results.json")
    return results


def _run_planning(cfg: EvalConfig, dataset, wm, metrics: MetricSet) -> dict:
    """CEM planning (drnwm.planning, the paper's preset: 32 samples, 4 s) towards each
    navigation_eval case's goal image, through `drnwm.planning.evaluate` (the loop `drnwm plan`
    runs); ATE / FDE / RPE in metres against the recorded path, and LPIPS between the plan's
    predicted final frame and the goal. Cost: LPIPS when its backbone is available, else pixel
    MSE (noted)."""
    ensure_index(dataset.root, "planning", cfg.cases)
    base = dataclasses.replace(PRESETS["paper"], rollout=cfg.mode)
    spacing = dataset.config.metric_waypoint_spacing
    cases = load_cases(dataset, base.horizon, num_context=context_frames(wm, dataset), index="navigation_eval")
    if cfg.cases is not None:
        cases = cases[:cfg.cases]
    lp = metrics.lpips
    has_lpips = not isinstance(lp, Unavailable)
    cost = (lambda p, g: lp(p, g.expand_as(p))) if has_lpips else pixel_mse
    prior = get_prior(dataset.config.name, dataset)
    per_seed = {"ate": [], "fde": [], "rpe": [], "lpips": []}
    for seed in cfg.seeds:
        rows = evaluate_planning(wm, cases, cost, prior, spacing, dataclasses.replace(base, seed=seed),
                                 final_cost=lp if has_lpips else None, progress=cfg.progress,
                                 desc=f"planning (seed {seed})")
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
