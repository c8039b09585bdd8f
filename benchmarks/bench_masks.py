"""Mask construction cost: time per 224 x 224 triplet (matching vs everything else) and masks/s of
`masks build` (2 workers) on a small generated synthetic dataset."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch


class _TimedMatcher:
    """Wraps a matcher and accumulates the seconds spent inside match() (SIFT detections of a frame
    are reused across the triplets that share it, as in `masks build`)."""

    def __init__(self, inner):
        self.inner, self.seconds, self.cpu = inner, 0.0, 0.0

    def match(self, a, b):
        t, c = time.perf_counter(), time.process_time()
        out = self.inner.match(a, b)
        self.seconds += time.perf_counter() - t
        self.cpu += time.process_time() - c
        return out


def _accuracy(quick: bool) -> list[dict]:
    """Intersection error and true-goal-token hit rate on synthetic triplets (p=c, g=c+2, f=c+4):
    SIFT + RANSAC F ("matches"), SIFT + pose F ("poses"), exact points + exact F ("exact")."""
    from drnwm.geometry.camera import backproject, project_points
    from drnwm.geometry.epipolar import fundamental_from_se2, pixel_to_token
    from drnwm.masks import MaskConfig, build_triplet_masks, masks_from_correspondences
    from drnwm.matching import SiftMatcher
    from drnwm.synthetic import World, default_camera

    w = World.from_seed(0)
    cam = default_camera(224)
    rng = np.random.default_rng(0)
    m = SiftMatcher()
    cfg = MaskConfig()
    n_traj = 1 if quick else 3
    stats = {s: {"err": [], "hit": [], "valid": [], "n": [], "gated": 0} for s in ("matches", "poses", "exact")}
    T = 0
    for traj in range(n_traj):
        poses = w.sample_trajectory(30, rng)
        rgbd = [w.render(p, cam, supersample=1) for p in poses]
        for c in range(3, 26, 3):
            p, g, f = c, c + 2, c + 4
            T += 1
            P = [torch.as_tensor(poses[i]) for i in (p, g, f)]
            for s in ("matches", "poses"):
                t = build_triplet_masks(rgbd[p][0], rgbd[g][0], rgbd[f][0], source=s, matcher=m, camera=cam,
                                        pose_p=P[0], pose_g=P[1], pose_f=P[2], cfg=cfg)
                st = stats[s]; st["gated"] += t.gated
                res = t.result; st["n"].append(len(t.pts_past)); st["valid"].append(res.n_valid)
                if res.n_valid == 0: continue
                xp = t.pts_past[res.valid].double()
                d = torch.tensor(rgbd[p][1][xp[:, 1].round().long(), xp[:, 0].round().long()], dtype=torch.float64)
                fin = torch.isfinite(d)
                X = backproject(xp[fin], d[fin], P[0], cam)
                xg, _ = project_points(X, P[1], cam)
                z = res.goal_points[res.valid][fin]
                st["err"] += (z - xg).norm(dim=-1).tolist()
                src_tok = pixel_to_token(xp[fin], (224, 224), (14, 14))
                st["hit"] += t.result.M_past[src_tok, pixel_to_token(xg, (224, 224), (14, 14))].tolist()
            # exact points + exact F (from depth), same min angle
            v, u = np.mgrid[3:224:8, 3:224:8]; d = rgbd[p][1][v, u]; k = np.isfinite(d)
            xp = torch.tensor(np.stack([u[k], v[k]], -1), dtype=torch.float64)
            X = backproject(xp, torch.tensor(d[k], dtype=torch.float64), P[0], cam)
            (xg, zg), (xf, zf) = project_points(X, P[1], cam), project_points(X, P[2], cam)
            ok = (zg > 0) & (zf > 0) & (xf >= -0.5).all(1) & (xf <= 223.5).all(1)
            res = masks_from_correspondences(xp[ok], xf[ok], fundamental_from_se2(P[0], P[1], cam),
                                             fundamental_from_se2(P[2], P[1], cam), min_angle_deg=cfg.min_angle_deg)
            st = stats["exact"]; st["n"].append(int(ok.sum())); st["valid"].append(res.n_valid)
            if res.n_valid:
                st["err"] += (res.goal_points[res.valid] - xg[ok][res.valid]).norm(dim=-1).tolist()
                st["hit"] += res.M_past[pixel_to_token(xp[ok][res.valid], (224, 224), (14, 14)),
                                        pixel_to_token(xg[ok][res.valid], (224, 224), (14, 14))].tolist()
    rows = []
    for s, st in stats.items():
        e = np.array(st["err"]) if st["err"] else np.array([np.nan])
        rows += [
            {"metric": f"intersection_err_median[{s}]", "value": float(np.median(e)), "unit": "px",
             "notes": f"{T} triplets, p90 {np.percentile(e, 90):.2f} px"},
            {"metric": f"true_goal_token_hit[{s}]", "value": 100 * float(np.mean(st["hit"] or [np.nan])), "unit": "%"},
            {"metric": f"valid_share[{s}]", "value": 100 * float(np.sum(st["valid"]) / max(1, np.sum(st["n"]))),
             "unit": "%", "notes": f"{np.mean(st['n']):.0f} correspondences/triplet, gated {st['gated']}/{T}"},
        ]
    return rows


def run(quick: bool = False) -> list[dict]:
    torch.set_num_threads(1)
    from drnwm.masks import MaskConfig, build_triplet_masks
    from drnwm.masks.cache import MaskCache, build_cache
    from drnwm.matching import SiftMatcher
    from drnwm.synthetic import World, default_camera
    from drnwm.synthetic.dataset import generate_dataset

    world, cam = World.from_seed(0), default_camera(224)
    rng = np.random.default_rng(0)
    poses = world.sample_trajectory(40, rng)
    imgs = [world.render(p, cam, supersample=1)[0] for p in poses]
    rows = []
    n = 6 if quick else 20
    for source in ("matches", "poses"):
        m = _TimedMatcher(SiftMatcher())
        total = cpu = 0.0
        build_triplet_masks(imgs[0], imgs[1], imgs[2], source=source, matcher=SiftMatcher(), camera=cam,
                            pose_p=torch.as_tensor(poses[0]), pose_g=torch.as_tensor(poses[1]),
                            pose_f=torch.as_tensor(poses[2]))  # warm-up (imports, first-call costs)
        for k in range(n):
            c = 3 + k
            p, g, f = c, c + 2, c + 4
            t, c0 = time.perf_counter(), time.process_time()
            build_triplet_masks(imgs[p], imgs[g], imgs[f], source=source, matcher=m, camera=cam,
                                pose_p=torch.as_tensor(poses[p]), pose_g=torch.as_tensor(poses[g]),
                                pose_f=torch.as_tensor(poses[f]), cfg=MaskConfig())
            total += time.perf_counter() - t
            cpu += time.process_time() - c0
        rest = total - m.seconds
        rest_cpu = cpu - m.cpu
        rows += [
            {"metric": f"triplet_total[{source}]", "value": 1e3 * total / n, "unit": "ms", "config": "sift 224px"},
            {"metric": f"triplet_matching[{source}]", "value": 1e3 * m.seconds / n, "unit": "ms"},
            {"metric": f"triplet_rest[{source}]", "value": 1e3 * rest / n, "unit": "ms"},
            {"metric": f"rest_share[{source}]", "value": 100 * rest / total, "unit": "%", "notes": "wall; target <= 10%"},
            {"metric": f"rest_share_cpu[{source}]", "value": 100 * rest_cpu / cpu, "unit": "%",
             "notes": f"process CPU time (robust to a busy machine); total {1e3 * cpu / n:.1f} ms CPU"},
        ]
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "ds"
        generate_dataset(data, trajectories=2 if quick else 4, frames=16 if quick else 24, size=224, seed=0,
                         test_fraction=0.0 if quick else 0.25, progress=False)
        for source in ("matches", "poses"):
            t = time.perf_counter()
            folder = build_cache(data, Path(tmp) / "cache", source=source, workers=2, progress=False)
            dt = time.perf_counter() - t
            count = len(MaskCache(folder))
            rows.append({"metric": f"masks_build[{source}]", "value": count / dt, "unit": "masks/s",
                         "notes": f"{count} masks, 2 workers, sift, 224px, {dt:.1f}s incl. process start"})
    return rows + _accuracy(quick)
