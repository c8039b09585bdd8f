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


MASK_CHOICES = ("as trained", "exact", "matcher", "off")
METRICS = ("se", "ed", "inliers", "psnr")
MAX_RUN_BYTES = 512 << 20  # a `probe chunks` JSON with stored frames is a few MiB; a larger file is not one


def check_chunk_request(n, chunk_sizes) -> None:
    """ConfigError unless n >= 1 chunks per length and the lengths are distinct integers >= 1."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"chunks per length must be an integer >= 1, got {n!r}")
    sizes = list(chunk_sizes)
    if not sizes or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1 for k in sizes):
        raise ConfigError(f"chunk lengths must be integers >= 1, got {sizes}")
    if len(set(sizes)) != len(sizes):
        raise ConfigError(f"chunk lengths must be distinct, got {sizes}")


def parse_chunk_sizes(text: str) -> tuple[int, ...]:
    """`--chunk-sizes 3,2,1` -> (3, 2, 1); ConfigError (one line) for anything else."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        sizes = tuple(int(p) for p in parts if p)
    except ValueError:
        raise ConfigError(f"--chunk-sizes {text!r}: give comma-separated chunk lengths >= 1, e.g. 3,2,1") from None
    if not sizes or any(k < 1 for k in sizes) or len(set(sizes)) != len(sizes):
        raise ConfigError(f"--chunk-sizes {text!r}: give distinct comma-separated chunk lengths >= 1, e.g. 3,2,1")
    return sizes


def chunks_fingerprint(dataset: GNMDataset, cases, num_context: int = 1) -> str:
    """Content fingerprint (drnwm.utils.outputs.cases_fingerprint) of every file the chunk cases
    read: per case (traj, c, K) the context frames c - num_context + 1 .. c, the chunk frames and the
    anchor c + K + 1, the trajectory's pose file, and the dataset's camera.json / world.json. Two
    datasets with the same trajectory names but other contents (a regenerated world) differ."""
    from drnwm.data.fingerprint import cases_fingerprint

    # (traj, c + j) with horizon 1 for j = 0 .. K: frames c + j - num_context + 1 .. c + j + 1, whose
    # union is exactly what the case reads
    pairs = {(str(t), int(c) + j) for t, c, K in cases for j in range(int(K) + 1)}
    return cases_fingerprint(dataset.root, sorted(pairs), horizon=1, num_context=int(num_context))


def chunk_cases(dataset: GNMDataset, split: str, n: int, chunk_sizes=(3, 2, 1), num_context: int = 1,
                seed: int = 0) -> list[tuple[str, int, int]]:
    """n chunks per chunk length: (trajectory, c = index of the last past frame, K), drawn with `seed`
    from every start whose anchor c + K + 1 exists; the same list for every model."""
    check_chunk_request(n, chunk_sizes)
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
    from drnwm.metrics.stats import relative_reduction_ci

    pairs = [(x[key], y[key]) for x, y in zip(a, b) if (K is None or x["K"] == K)
             and (x["traj"], x["c"], x["K"]) == (y["traj"], y["c"], y["K"])
             and math.isfinite(x[key]) and math.isfinite(y[key])]
    n_all = sum(1 for x in a if K is None or x["K"] == K)
    if not pairs:
        return {"n": 0, "n_all": n_all, "change": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    va, vb = np.array(pairs).T
    r, lo, hi = relative_reduction_ci(va, vb)  # 1 - mean(b)/mean(a)
    out = {"n": len(pairs), "n_all": n_all, "a_mean": float(va.mean()), "b_mean": float(vb.mean()),
           "change": -r, "ci_low": -hi, "ci_high": -lo}
    members = [(x["members"], y["members"]) for x, y in zip(a, b) if (K is None or x["K"] == K)
               and (x["traj"], x["c"], x["K"]) == (y["traj"], y["c"], y["K"])
               and math.isfinite(x[key]) and math.isfinite(y[key])] if "members" in a[0] and "members" in b[0] else []
    if len(members) >= 2:  # both arms pooled over training seeds: a CI that resamples the seeds too
        from drnwm.metrics.stats import seeds_and_cases_relative_ci

        out["seeds_ci_low"], out["seeds_ci_high"] = seeds_and_cases_relative_ci(
            [m for m, _ in members], [m for _, m in members])
    return out


REFERENCE_MODELS = ("oracle", "copy-last")


def load_chunk_model(checkpoint: str | Path, dataset: GNMDataset, *, steps: int = 10, masks: str = "as trained"):
    """The AC-DiT world model of `checkpoint` for the chunk test. masks: "as trained" (its own mask
    source: the matcher, or exact correspondences for a model trained with them; none for a model
    trained without masks), "exact", "matcher" or "off". exact / matcher for a model trained without
    masks (or one whose world model cannot build them) is a ConfigError: nothing would be applied.
    -> (world model, the mask source it was trained with: "none" | "exact" | "poses" | ...);
    `applied_masks(wm)` says what the world model applies."""
    import json

    from drnwm.rollout.factory import load_world_model
    from drnwm.synthetic.geometry import ExactCorrespondences

    if masks not in MASK_CHOICES:
        raise ConfigError(f"--masks {masks!r}: use one of {' | '.join(MASK_CHOICES)}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"--steps must be an integer >= 1 (DDIM steps), got {steps!r}")
    if str(checkpoint) in REFERENCE_MODELS:  # reference rows: the world rendered at the true poses, or p copied
        if masks not in ("as trained", "off"):
            raise ConfigError(f"--masks {masks}: {checkpoint} is a reference row without masks")
        return load_world_model(str(checkpoint), dataset), "none"
    cfg = json.loads((Path(checkpoint) / "config.json").read_text())
    trained = (cfg.get("masks") or {}).get("source", "none") if (cfg.get("model") or {}).get("use_mask") else "none"
    if masks in ("exact", "matcher") and trained == "none":
        raise ConfigError(f"--masks {masks}: {checkpoint} was trained without epipolar masks, so its world model "
                          "cannot apply them; use --masks off (or as trained)")
    off = masks == "off" or (masks == "as trained" and trained == "none")
    wm = load_world_model(str(checkpoint), dataset, sampler="ddim", steps=steps, use_mask=False if off else None)
    want = trained if masks == "as trained" else masks
    if masks in ("exact", "matcher") and not getattr(wm, "use_masks", False):
        raise ConfigError(f"--masks {masks}: the world model of {checkpoint} cannot apply epipolar masks "
                          f"({'; '.join(getattr(wm, 'notes', [])) or 'no masks'})")
    if want == "exact":
        wm.use_exact_correspondences(ExactCorrespondences(dataset.root, camera=dataset.camera))
    return wm, trained


def applied_masks(wm) -> str:
    """The masks `wm` applies (after a run: a world model that could not build them switched them
    off): "exact" (the world's exact correspondences), "matcher" (matches of the past frame with the
    anchor) or "off"."""
    if not getattr(wm, "use_masks", False):
        return "off"
    return "exact" if getattr(wm, "exact_correspondences", None) is not None else "matcher"


def summarize(res: list[dict]) -> str:
    lines = []
    for K in sorted({r["K"] for r in res}, reverse=True):
        part = [r for r in res if r["K"] == K]
        ok = [r for r in part if math.isfinite(r["se"])]
        lines.append(f"K={K}: {len(part)} chunks, {len(ok)} scored (>= 8 matches in some frame), "
                     f"{sum(r['all_matched'] for r in part)} in every frame; SE {np.mean([r['se'] for r in ok]):.2f}, "
                     f"ED {np.mean([r['ed'] for r in ok]):.3f} px, PSNR {np.mean([r['psnr'] for r in part]):.2f} dB")
    return "\n".join(lines)


def read_chunk_run(path: str | Path, metric: str = "se") -> dict:
    """A `probe chunks` JSON file, checked: a regular file (a FIFO or device is refused without
    blocking) of at most MAX_RUN_BYTES, valid JSON, a `chunks` list of rows with traj / c / K and
    `metric`, its data fingerprint and case list. DataError (one line) otherwise."""
    import json

    from drnwm.utils.io import open_regular
    from drnwm.errors import DataError

    path = Path(path)
    try:
        with open_regular(path) as f:
            raw = f.read(MAX_RUN_BYTES + 1)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except DataError:
        raise
    except OSError as e:
        raise DataError(f"{path}: cannot read it ({e.strerror or e})") from None
    if len(raw) > MAX_RUN_BYTES:
        raise DataError(f"{path}: larger than {MAX_RUN_BYTES >> 20} MiB; not a `drnwm probe chunks` output")
    try:
        run = json.loads(raw)
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise DataError(f"{path}: not valid JSON ({type(e).__name__})") from None
    if not isinstance(run, dict) or not isinstance(run.get("chunks"), list):
        raise DataError(f"{path}: no `chunks` list; not a `drnwm probe chunks` output")
    is_int = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
    for i, r in enumerate(run["chunks"]):
        if not (isinstance(r, dict) and isinstance(r.get("traj"), str) and is_int(r.get("c")) and is_int(r.get("K"))):
            raise DataError(f"{path}: chunk {i} is not a row with traj, c and K; not a `drnwm probe chunks` output")
        v = r.get(metric)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise DataError(f"{path}: chunk {i} has no number for --metric {metric}")
    fp = run.get("data_fingerprint")
    if not isinstance(fp, str) or not fp:
        raise DataError(f"{path}: records no data fingerprint (written before `probe chunks` recorded one), so "
                        "what data its chunks read is unknown; re-run `drnwm probe chunks`")
    cases = run.get("cases")
    if (not isinstance(cases, list) or not all(isinstance(c, list) and len(c) == 3 and isinstance(c[0], str)
                                               and is_int(c[1]) and is_int(c[2]) for c in cases)):
        raise DataError(f"{path}: records no case list; re-run `drnwm probe chunks`")
    if [[r["traj"], r["c"], r["K"]] for r in run["chunks"]] != cases:
        raise DataError(f"{path}: its chunks do not match its case list; re-run `drnwm probe chunks`")
    return run


def check_same_cases(loaded: list[dict], names: list[str]) -> None:
    """DataError unless every run read the same data (fingerprint) and scored the same case list as
    the first: only then do their chunks pair."""
    from drnwm.errors import DataError

    ref = loaded[0]
    for name, run in zip(names[1:], loaded[1:]):
        if run["cases"] != ref["cases"]:
            raise DataError(f"{name} and {names[0]} scored different chunk lists ({len(run['cases'])} vs "
                            f"{len(ref['cases'])} chunks): use the same --split, --chunks, --chunk-sizes and "
                            "--case-seed")
        if run["data_fingerprint"] != ref["data_fingerprint"]:
            raise DataError(f"{name} and {names[0]} read different data: the same chunk list from files with other "
                            f"contents (data fingerprint {run['data_fingerprint']} vs {ref['data_fingerprint']}): "
                            "their chunks do not pair; score both on one dataset")


def pool_runs(runs: list[dict], names: list[str], metric: str = "se") -> dict:
    """One run whose `metric` per chunk is the mean over `runs` (e.g. the training seeds of one arm),
    NaN where any of them did not score the chunk, so that a pooled arm pairs chunk by chunk with
    another; the runs must have scored the same chunks on the same data (`check_same_cases`)."""
    check_same_cases(runs, names)
    chunks = []
    for rows in zip(*(r["chunks"] for r in runs)):
        vals = [float(r[metric]) for r in rows]
        mean = float(np.mean(vals)) if all(math.isfinite(v) for v in vals) else math.nan
        chunks.append({"traj": rows[0]["traj"], "c": rows[0]["c"], "K": rows[0]["K"], metric: mean,
                       "members": vals})
    return {**{k: v for k, v in runs[0].items() if k != "chunks"}, "chunks": chunks, "pooled": names}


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
            seeds = (f"; seeds and chunks resampled [{p['seeds_ci_low']:+.1%}, {p['seeds_ci_high']:+.1%}]"
                     if "seeds_ci_low" in p else "")
            cells.append(f"{label}: {p.get('a_mean', math.nan):.3f} -> {p.get('b_mean', math.nan):.3f} "
                         f"{p['change']:+.1%} [{p['ci_low']:+.1%}, {p['ci_high']:+.1%}]{seeds} (n={p['n']}/{p['n_all']})")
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
