"""How many triplets of a small-image synthetic world pass the epipolar-mask gate, per matching setting.

    python lab/mask_gating_probe.py [--size 64 --trajectories 3 --frames 40 --seed 0 --profile classic]
        [--matcher sift --upscale 1] [--geometry-scale 1] [--oracle] [--data DIR --max-trajectories N] [--json OUT]
        [--n-min 16 --n-sat 64]   (other thresholds than the paper's: a labelled deviation)

Renders a synthetic world (drnwm.synthetic) into a temporary folder (or reads --data, a generated
dataset, taking the first --max-trajectories of each split), then for every chunk of every
trajectory (p = last context frame c, goals c+1..c+3, future anchor f = c+4: the triplets of
`drnwm.masks.cache.triplets`, i.e. of training with masks.source poses / cache) builds the masks
at the paper's thresholds (n_min 16, n_sat 64, tau_rel 0.1) on a 16 x 16 token grid (--grid; with --anchor-model its own token grid), with

- source "poses" through `drnwm.masks.chunk.chunk_masks` (the training and inference builder);
- source "matches" (the paper's training path: RANSAC F on p-g, p-f, f-g);
- with --oracle also "oracle geometry": exact p-f correspondences from the world's depth, with
  F from the poses (privileged 3-D information: an upper bound, never a paper-like row).

Matching: --matcher (sift | klt | dense) on the frames enlarged --upscale times (`matcher_for`), or, with
--geometry-scale S, on the same views rendered at S x the resolution (`drnwm.synthetic.geometry`).
With --compare A.json B.json (two runs' --json files) it matches nothing: it pairs the two
runs' ungated shares over their common trajectories, per split and source (B - A, a 95% CI
resampling whole trajectories, and on how many trajectories B opens more / fewer triplets).

Prints, per split and source: triplets, share not gated, share with a restricting mask (not gated
and at least one valid intersection, so some row is not all True), the median p-f match count and
the median valid intersections of the ungated triplets. docs/masks.md quotes its output.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def exact_match_error(world, camera, pose_p, pose_f, kp, kf, threshold):
    """Pixel error of the p-f matches within `threshold` px of the pose line F_{p->f} (the ones the
    masks keep) against the exact correspondence of the true poses and the world's depth at p."""
    import torch

    from drnwm.geometry.camera import backproject, project_points
    from drnwm.geometry.epipolar import epipolar_distance, fundamental_from_se2

    if len(kp) == 0:
        return np.zeros(0)
    H, W = camera.height, camera.width
    _, depth = world.render(pose_p.numpy(), camera, supersample=1)
    u, v = kp[:, 0].round().long().clamp(0, W - 1), kp[:, 1].round().long().clamp(0, H - 1)
    d = torch.from_numpy(depth)[v, u].double()
    near = epipolar_distance(fundamental_from_se2(pose_p, pose_f, camera), kp.double(), kf.double()) <= threshold
    sel = near & torch.isfinite(d)
    xf, _ = project_points(backproject(kp[sel].double(), d[sel], pose_p, camera), pose_f, camera)
    return (xf - kf[sel].double()).norm(dim=-1).numpy()


def generated_anchor(wm, ds, traj, poses, c, f, seed):
    """The frame at f generated one-shot by world model `wm` from the context frames c-3..c."""
    import torch

    from drnwm.geometry.se2 import relative_pose
    from drnwm.rollout.api import GenerationRequest

    ctx = ds.frames(traj, range(c - 3, c + 1))
    req = GenerationRequest(context=ctx, rel_poses=relative_pose(poses[c], poses[f]).reshape(1, 3).float(),
                            rel_t=torch.tensor([f - c]), seed=seed)
    return wm.generate([req])[0][0]


def ungated_share_ci(per_traj: list[tuple[int, int]], n_resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% CI of the pooled ungated share, resampling whole trajectories (a trajectory's triplets
    overlap in frames and motion, so they are not independent): [(triplets, ungated), ...] -> (lo, hi)."""
    if not per_traj:
        return float("nan"), float("nan")
    counts = np.asarray(per_traj, dtype=float)
    idx = np.random.default_rng(seed).integers(0, len(counts), size=(n_resamples, len(counts)))
    shares = counts[idx, 1].sum(1) / np.maximum(counts[idx, 0].sum(1), 1)
    lo, hi = np.percentile(shares, [2.5, 97.5])
    return float(lo), float(hi)


def paired_share_difference(a: dict, b: dict, n_resamples: int = 2000, seed: int = 0) -> dict:
    """B's pooled ungated share minus A's over their common trajectories, {traj: (triplets, ungated)}
    each, with a 95% CI resampling whole trajectories (both runs' counts of a drawn trajectory move
    together) and the trajectories where B opens more / fewer triplets."""
    common = sorted(set(a) & set(b))
    if not common:
        raise SystemExit("--compare: the two runs share no trajectory")
    for t in common:
        if int(a[t][0]) != int(b[t][0]):
            raise SystemExit(f"--compare: {t} has {a[t][0]} triplets in one run and {b[t][0]} in the other; "
                             "run both with the same --data, --max-trajectories and --chunk-stride")
    A = np.asarray([a[t] for t in common], dtype=float)
    B = np.asarray([b[t] for t in common], dtype=float)
    # with the triplet counts equal, B's share minus A's is the pooled share of (triplets, B - A
    # ungated): the same trajectory bootstrap as a single run's CI
    ci = ungated_share_ci(list(zip(A[:, 0], B[:, 1] - A[:, 1])), n_resamples=n_resamples, seed=seed)
    total = max(A[:, 0].sum(), 1)
    return {"trajectories": len(common), "a": A[:, 1].sum() / total, "b": B[:, 1].sum() / total,
            "diff": (B[:, 1].sum() - A[:, 1].sum()) / total, "ci": ci,
            "b_more": int((B[:, 1] > A[:, 1]).sum()), "b_fewer": int((B[:, 1] < A[:, 1]).sum())}


def compare_runs(path_a: Path, path_b: Path) -> None:
    """Print `paired_share_difference` for every split and source the two --json files share."""
    runs = []
    for path in (path_a, path_b):
        try:
            run = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"--compare: {path} is not a --json file of this probe ({type(e).__name__}: {e})")
        if not isinstance(run, dict) or not isinstance(run.get("splits"), dict):
            raise SystemExit(f"--compare: {path} is not a --json file of this probe (no 'splits' table)")
        runs.append(run)
    for split in sorted(set(runs[0]["splits"]) & set(runs[1]["splits"])):
        sources = [r["splits"][split]["sources"] for r in runs]
        for source in sorted(set(sources[0]) & set(sources[1])):
            counts = [{t: tuple(v) for t, v in s[source].get("per_trajectory_triplets_ungated", {}).items()}
                      for s in sources]
            if not counts[0] or not counts[1]:
                continue
            d = paired_share_difference(*counts)
            print(f"[{split}] {source}: ungated {100 * d['a']:.1f} % -> {100 * d['b']:.1f} %, "
                  f"B - A {100 * d['diff']:+.1f} points [{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}] "
                  f"(95% CI over {d['trajectories']} trajectories), B opens more on {d['b_more']}, fewer on {d['b_fewer']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--trajectories", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="classic")
    ap.add_argument("--test-fraction", type=float, default=0.0)
    ap.add_argument("--matcher", default="sift", help="sift | klt | dense (drnwm.masks.chunk.matcher_for)")
    ap.add_argument("--upscale", type=float, default=1.0, help="the matcher works on the frames enlarged this much")
    ap.add_argument("--geometry-scale", type=int, default=1, help="SIFT on the views rendered at this multiple")
    ap.add_argument("--sources", default="poses,matches")
    ap.add_argument("--oracle", action="store_true", help="also the oracle-geometry upper bound (exact depth)")
    ap.add_argument("--data", default=None, help="an existing synthetic dataset instead of rendering one")
    ap.add_argument("--max-trajectories", type=int, default=None, help="with --data: per split, the first N")
    ap.add_argument("--anchor-model", default=None,
                    help="a world model (checkpoint folder): the future anchor f is generated by it from the "
                         "4 context frames (one-shot, offset 4), as at inference; source poses only")
    ap.add_argument("--generate-past", action="store_true",
                    help="with --anchor-model: p is generated too (one-shot from frames c-7..c-4, offset 4), as in a "
                         "rolling anchor-guided rollout where both frames a mask is matched on are generated")
    ap.add_argument("--anchor-steps", type=int, default=20, help="DDIM steps of --anchor-model")
    ap.add_argument("--chunk-stride", type=int, default=1, help="every n-th chunk start of a trajectory")
    ap.add_argument("--grid", type=int, default=None,
                    help="token grid side of the masks (default: --anchor-model's token grid, else 16); the gated "
                         "share does not depend on it, the restricting share does")
    ap.add_argument("--n-min", type=int, default=None,
                    help="gating threshold n_min (default the paper's 16; any other value is a labelled deviation)")
    ap.add_argument("--n-sat", type=int, default=None, help="gating saturation n_sat (default the paper's 64)")
    ap.add_argument("--match-error", action="store_true",
                    help="also the error of the pose-consistent p-f matches (the ones the masks use) against the "
                         "exact correspondence of the true poses and the world's depth (a check of the matcher)")
    ap.add_argument("--json", default=None, help="write the numbers here")
    ap.add_argument("--compare", nargs=2, type=Path, default=None, metavar=("A.json", "B.json"),
                    help="pair two runs' --json files by trajectory (B - A) instead of matching")
    a = ap.parse_args()
    if a.compare:
        compare_runs(*a.compare)
        return
    if a.grid is None:
        a.grid = 16
        if a.anchor_model is not None:  # the grid the model's inference masks are built on
            from drnwm.models.checkpoint import config_value

            config = json.loads((Path(a.anchor_model) / "config.json").read_text())
            a.grid = int(config_value(config, "input_size")) // int(config_value(config, "patch_size"))

    import torch

    from drnwm.data.gnm import GNMDataset
    from drnwm.masks import MaskConfig, build_triplet_masks
    from drnwm.masks.chunk import chunk_masks, matcher_for, smooth_chunk
    from drnwm.synthetic import World, generate_dataset
    from drnwm.synthetic.geometry import ExactCorrespondences, GeometryFrames

    torch.set_num_threads(1)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        if a.data is None:
            root = Path(tmp) / "data"
            generate_dataset(root, trajectories=a.trajectories, frames=a.frames, size=a.size, seed=a.seed,
                             test_fraction=a.test_fraction, progress=False, profile=a.profile)
        else:
            root = Path(a.data)
        ds = GNMDataset(root, image_size=None)
        size = ds.image_size
        geo = GeometryFrames(root, a.geometry_scale) if a.geometry_scale > 1 else None
        gsize = size * a.geometry_scale
        cam = geo.camera if geo is not None else ds.camera
        thresholds = {k: v for k, v in (("n_min", a.n_min), ("n_sat", a.n_sat)) if v is not None}
        if thresholds:
            print(f"DEVIATION from the paper's thresholds: {thresholds}")
        cfg = MaskConfig(image_size=(gsize, gsize), grid=(a.grid, a.grid), **thresholds)
        matcher = matcher_for(MaskConfig(matcher=a.matcher, match_upscale=a.upscale))
        world = World.load(root) if a.match_error else None
        exact = ExactCorrespondences(root) if a.oracle else None  # privileged: the upper-bound row only
        oracle_cfg = MaskConfig(image_size=(size, size), grid=(a.grid, a.grid), **thresholds)
        sources = [s for s in a.sources.split(",") if s] + (["oracle"] if a.oracle else [])
        anchor_wm = None
        if a.anchor_model is not None:
            from drnwm.rollout.factory import load_world_model

            if geo is not None or sources != ["poses"]:
                raise SystemExit("--anchor-model needs --sources poses and no --geometry-scale")
            anchor_wm = load_world_model(a.anchor_model, ds, sampler="ddim", steps=a.anchor_steps)
        if a.generate_past and anchor_wm is None:
            raise SystemExit("--generate-past needs --anchor-model")
        splits = [s for s in ("train", "test") if s in ds.splits()] or [None]
        out = {"settings": {k: v for k, v in vars(a).items() if k != "json"}, "size": size, "splits": {}}
        for split in splits:
            trajs = ds.trajectories(split)[: a.max_trajectories] if a.max_trajectories else ds.trajectories(split)
            if not trajs:
                continue
            # per source: {traj: (triplets, ungated)}, restricting count, restricted rows of the ungated
            stats = {s: {"restrict": 0, "valid": [], "per_traj": {}} for s in sources}
            n_matches, match_errors = [], []
            for traj in trajs:
                poses = ds.poses(traj)

                def img(i):
                    return geo.frame(poses[i]) if geo is not None else ds.frame(traj, i)

                first = 7 if a.generate_past else 3
                for c in range(first, ds.num_frames(traj) - 4, a.chunk_stride):
                    goals, f = [c + 1, c + 2, c + 3], c + 4
                    if anchor_wm is not None:
                        img_f = generated_anchor(anchor_wm, ds, traj, poses, c, f, seed=len(n_matches))
                    else:
                        img_f = img(f)
                    img_p = img(c)
                    if a.generate_past:
                        img_p = generated_anchor(anchor_wm, ds, traj, poses, c - 4, c, seed=10_000 + len(n_matches))
                    pf = matcher.match(img_p, img_f)[:2]
                    n_matches.append(len(pf[0]))
                    if a.match_error:
                        match_errors.append(exact_match_error(world, ds.camera, poses[c], poses[f], *pf,
                                                              cfg.ransac_threshold))
                    for source in sources:
                        if source == "poses":
                            cm = chunk_masks(img_p, img_f, cam, poses[c], poses[goals], poses[f], cfg, matcher)
                        elif source == "matches":
                            tms = [build_triplet_masks(img(c), img(g), img(f), source="matches", matcher=matcher,
                                                       cfg=cfg, pf_matches=pf) for g in goals]
                            cm = smooth_chunk([t.M_past for t in tms], [t.M_fut for t in tms],
                                              [t.reliability for t in tms], cfg, [t.gated for t in tms])
                        else:
                            cm = chunk_masks(ds.frame(traj, c), ds.frame(traj, f), ds.camera, poses[c], poses[goals],
                                             poses[f], oracle_cfg, matcher, pf_matches=exact(poses[c], poses[f]))
                        st = stats[source]
                        tn, to = st["per_traj"].get(traj, (0, 0))
                        for k in range(len(goals)):
                            tn += 1
                            if not bool(cm.gated[k]):
                                to += 1
                                restricted = bool((~cm.mask_past[k]).any())
                                st["restrict"] += int(restricted)
                                st["valid"].append(int((~cm.mask_past[k]).any(1).sum()))
                        st["per_traj"][traj] = (tn, to)
            q = np.percentile(n_matches, [10, 50, 90]) if n_matches else [0, 0, 0]
            name = split or "all"
            print(f"[{name}] {len(trajs)} trajectories at {size} px, {a.matcher} upscale {a.upscale:g}, geometry scale "
                  f"{a.geometry_scale}{', anchor generated by ' + a.anchor_model if a.anchor_model else ''}: "
                  f"p-f matches median {q[1]:.0f} (p10 {q[0]:.0f}, p90 {q[2]:.0f})")
            res = {"trajectories": len(trajs), "pf_matches_p10_p50_p90": [float(v) for v in q], "sources": {}}
            if a.match_error:
                e = np.concatenate(match_errors) if match_errors else np.zeros(0)
                res["match_error_px"] = {"median": float(np.median(e)) if len(e) else None,
                                         "within_1_5px": float((e < 1.5).mean()) if len(e) else None, "n": int(len(e))}
                print(f"  pose-consistent p-f matches vs the exact correspondence: {len(e)} matches, median error "
                      f"{res['match_error_px']['median']} px, within 1.5 px {res['match_error_px']['within_1_5px']}")
            for source, st in stats.items():
                n_triplets = sum(t for t, _ in st["per_traj"].values())
                n_open = sum(o for _, o in st["per_traj"].values())
                n = max(n_triplets, 1)
                rows = float(np.median(st["valid"])) if st["valid"] else 0.0
                label = "oracle geometry (exact depth, upper bound)" if source == "oracle" else source
                lo, hi = ungated_share_ci(list(st["per_traj"].values()))
                print(f"  {label}: {n_triplets} triplets, not gated {100 * n_open / n:.1f} % "
                      f"[{100 * lo:.1f}, {100 * hi:.1f}] (95% CI, bootstrap over the {len(st['per_traj'])} trajectories), "
                      f"restricting {100 * st['restrict'] / n:.1f} %, median restricted source rows (ungated) {rows:.0f}")
                res["sources"][source] = {"triplets": n_triplets, "ungated": n_open / n,
                                          "ungated_ci95_over_trajectories": [lo, hi],
                                          "per_trajectory_triplets_ungated": {t: list(v) for t, v in st["per_traj"].items()},
                                          "restricting": st["restrict"] / n, "median_restricted_rows": rows}
            out["splits"][name] = res
    out["seconds"] = time.time() - t0
    print(f"{out['seconds']:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
