"""Teacher-forced chunk test: each chunk generated from the TRUE past frames and the TRUE future
anchor (so the masks are as reliable as they get), scored on its chunk frames only.

The primary endpoint of the masks experiment (docs/experiments/masks.md) is the per-chunk Sampson
error of the generated frames against the commanded geometry: F from the true poses of the past
frame p (the last context frame) and of each chunk frame, matches between the real p and the
generated frame by SIFT on frames enlarged 4x with the ratio test and the mutual check (matches are
not filtered by the F that scores them, which would cap the score at the filter's threshold); per
frame the median over its matches; per chunk the mean over its frames that have >= 8 matches.
Secondary: the epipolar distance the same way, the share of matches within 8 px of their epipolar
line, PSNR against the true frames, and whether the chunk had >= 8 matches in every frame.

The same chunks (trajectory, start, length), seeds and sampler for every model, so two models'
results pair chunk by chunk.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError
from drnwm.eval.geometric import frame_geometry
from drnwm.matching import SiftMatcher

SCORE_UPSCALE = 4  # SIFT on 64 px frames finds too few matches at 1x (docs/masks.md)


def chunk_cases(dataset: GNMDataset, split: str, n: int, chunk_sizes=(3, 2, 1), num_context: int = 1,
                seed: int = 0) -> list[tuple[str, int, int]]:
    """n chunks per chunk length: (trajectory, c = index of the last past frame, K), drawn with `seed`
    from every start whose anchor c + K + 1 exists; the same list for every model."""
    rng = np.random.default_rng(seed)
    trajs = dataset.trajectories(split)
    out = []
    for K in chunk_sizes:
        starts = [(t, c) for t in trajs for c in range(num_context - 1, dataset.num_frames(t) - K - 1)]
        if not starts:
            raise ConfigError(f"split {split!r} has no room for chunks of {K} frames")
        pick = rng.choice(len(starts), size=min(n, len(starts)), replace=False)
        out += [(starts[i][0], int(starts[i][1]), int(K)) for i in sorted(pick)]
    return out


def teacher_forced_chunks(world_model, dataset: GNMDataset, cases, *, seed: int = 0, batch: int = 8,
                          progress: bool = True, keep_frames: int = 0) -> list[dict]:
    """Generate every case's chunk with `world_model` (a drnwm.rollout WorldModel that takes a future
    anchor) from its true past frames and true anchor; score it (module doc). -> one dict per case;
    the first `keep_frames` cases also carry "images": uint8 (2, K + 2, H, W, 3), row 0 the truth
    (past frame, chunk frames, anchor), row 1 the same with the generated chunk frames."""
    from drnwm.utils.images import to_uint8

    from drnwm.rollout.api import RolloutCase
    from drnwm.rollout.rollout import make_request, request_seed
    from drnwm.rollout.schedule import RequestSpec

    matcher = SiftMatcher(upscale=SCORE_UPSCALE)
    camera = dataset.camera
    n_ctx = int(getattr(getattr(getattr(world_model, "model", None), "cfg", None), "context_size", 1))
    out = []
    for start in tqdm(range(0, len(cases), batch), desc="chunks", disable=not progress, unit="batch"):
        reqs, meta = [], []
        for traj, c, K in cases[start:start + batch]:
            poses = dataset.poses(traj)
            ctx_idx = list(range(c - n_ctx + 1, c + 1))
            frames = dataset.frames(traj, ctx_idx + list(range(c + 1, c + K + 2)))
            case = RolloutCase(context=frames[:n_ctx], context_poses=poses[ctx_idx],
                               future_poses=poses[c + 1:c + K + 2], gt_frames=frames[n_ctx:], traj=traj, time=c)
            known = {i - c: frames[j] for j, i in enumerate(ctx_idx)}
            known[K + 1] = frames[-1]  # the true anchor
            spec = RequestSpec(list(range(1, K + 1)), [i - c for i in ctx_idx], K + 1)
            reqs.append(make_request(case, known, spec, seed=request_seed(seed, case, spec)))
            meta.append((traj, c, K, case))
        gens = world_model.generate(reqs, generator=torch.Generator().manual_seed(seed))
        for (traj, c, K, case), gen in zip(meta, gens):
            p = case.context[-1]
            frames = []
            for j in range(K):
                g = frame_geometry(p, gen[j], matcher, camera, case.context_poses[-1], case.future_poses[j])
                mse = float(((gen[j].float().clamp(-1, 1) - case.gt_frames[j]) ** 2).mean() / 4.0)  # in [0, 1]^2
                frames.append({"se": g.se_median, "ed": g.ed_median, "inliers": g.inlier_fraction,
                               "n_matches": g.n_matches, "ok": g.ok,
                               "psnr": 10 * math.log10(1.0 / max(mse, 1e-10))})
            ok = [f for f in frames if f["ok"]]
            mean = lambda k: float(np.mean([f[k] for f in ok])) if ok else math.nan  # noqa: E731
            row = {"traj": traj, "c": c, "K": K, "se": mean("se"), "ed": mean("ed"), "inliers": mean("inliers"),
                   "all_matched": len(ok) == K, "psnr": float(np.mean([f["psnr"] for f in frames])),
                   "frames": frames}
            if len(out) < keep_frames:
                truth = torch.cat([p[None], case.gt_frames])  # p, chunk frames, anchor
                made = torch.cat([p[None], gen[:K].float().clamp(-1, 1), case.gt_frames[-1:]])
                row["images"] = np.stack([to_uint8(truth), to_uint8(made)])
            out.append(row)
    return out


def paired_relative(a: list[dict], b: list[dict], key: str = "se", K: int | None = None) -> dict:
    """mean(b) / mean(a) - 1 over the chunks both scored (finite in both), with a paired 95% bootstrap CI
    (chunks resampled jointly): negative = b lower. a, b: `teacher_forced_chunks` outputs of one case list."""
    from drnwm.eval.stats import relative_reduction_ci

    pairs = [(x[key], y[key]) for x, y in zip(a, b) if (K is None or x["K"] == K)
             and (x["traj"], x["c"], x["K"]) == (y["traj"], y["c"], y["K"])
             and math.isfinite(x[key]) and math.isfinite(y[key])]
    n_all = sum(1 for x in a if K is None or x["K"] == K)
    if not pairs:
        return {"n": 0, "n_all": n_all, "change": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    va, vb = np.array(pairs).T
    r, lo, hi = relative_reduction_ci(va, vb)  # 1 - mean(b)/mean(a)
    return {"n": len(pairs), "n_all": n_all, "a_mean": float(va.mean()), "b_mean": float(vb.mean()),
            "change": -r, "ci_low": -hi, "ci_high": -lo}


def load_chunk_model(checkpoint: str | Path, dataset: GNMDataset, *, steps: int = 10, masks: str = "as trained"):
    """The AC-DiT world model of `checkpoint` for the chunk test. masks: "as trained" (its own mask
    source: the matcher, or exact correspondences for a model trained with them), "exact", "matcher"
    or "off"."""
    import json

    from drnwm.rollout.factory import load_world_model
    from drnwm.synthetic.geometry import ExactCorrespondences

    cfg = json.loads((Path(checkpoint) / "config.json").read_text())
    trained = (cfg.get("masks") or {}).get("source", "none") if (cfg.get("model") or {}).get("use_mask") else "none"
    wm = load_world_model(str(checkpoint), dataset, sampler="ddim", steps=steps,
                          use_mask=False if masks == "off" else None)
    want = trained if masks == "as trained" else masks
    if want == "exact":
        wm.use_exact_correspondences(ExactCorrespondences(dataset.root, camera=dataset.camera))
    return wm, trained


def summarize(res: list[dict]) -> str:
    lines = []
    for K in sorted({r["K"] for r in res}, reverse=True):
        part = [r for r in res if r["K"] == K]
        ok = [r for r in part if math.isfinite(r["se"])]
        lines.append(f"K={K}: {len(part)} chunks, {len(ok)} scored (>= 8 matches in some frame), "
                     f"{sum(r['all_matched'] for r in part)} in every frame; SE {np.mean([r['se'] for r in ok]):.2f}, "
                     f"ED {np.mean([r['ed'] for r in ok]):.3f} px, PSNR {np.mean([r['psnr'] for r in part]):.2f} dB")
    return "\n".join(lines)


def compare_runs(loaded: list[dict], names: list[str], metric: str = "se") -> str:
    """A table: each run against the first, per chunk length and over all (paired_relative)."""
    ref = loaded[0]["chunks"]
    sizes = sorted({r["K"] for r in ref}, reverse=True)
    lines = [f"{metric}: mean and change vs {names[0]} (paired 95% CI over the chunks both scored)"]
    for name, run in zip(names[1:], loaded[1:]):
        cells = []
        for K in [*sizes, None]:
            p = paired_relative(ref, run["chunks"], metric, K)
            label = f"K={K}" if K is not None else "all"
            cells.append(f"{label}: {p.get('a_mean', math.nan):.3f} -> {p.get('b_mean', math.nan):.3f} "
                         f"{p['change']:+.1%} [{p['ci_low']:+.1%}, {p['ci_high']:+.1%}] (n={p['n']}/{p['n_all']})")
        lines.append(f"{name}:\n  " + "\n  ".join(cells))
    return "\n".join(lines)


def strip_image(rows: list[dict], labels: list[str]) -> np.ndarray:
    """uint8 image: for each case, the truth row then one generated row per run (rows[i] is a list of
    the runs' results for case i, each with "images"); the past frame, the K chunk frames, the anchor."""
    lines = []
    for per_run in rows:
        lines.append(per_run[0]["images"][0])
        lines += [r["images"][1] for r in per_run]
    width = max(line.shape[0] for line in lines)
    pad = lambda a: np.concatenate([a, np.zeros((width - a.shape[0],) + a.shape[1:], np.uint8)]) if a.shape[0] < width else a  # noqa: E731
    return np.concatenate([np.concatenate(list(pad(line)), axis=1) for line in lines], axis=0)
