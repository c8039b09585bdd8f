"""How many SIFT past-future matches small frames give, and how many triplets pass the mask gate.

    python scripts/mask_gating_probe.py [--size 64 --trajectories 3 --frames 40 --seed 0 --upscale 1]

Renders a synthetic world (drnwm.world) into a temporary folder, then for every training triplet
(p = last context frame c, goals c+1..c+3, future anchor f = c+4; `drnwm.masks.cache.triplets`)
counts SIFT p-f matches (`SiftMatcher(upscale=s)`: detection on the image enlarged s times) and
builds the masks with both sources at the paper's thresholds (n_min 16, n_sat 64, tau 0.1) on a
16 x 16 token grid. Prints the match-count quantiles and, per source, the share of triplets with
r > 0 and the share not gated. docs/masks.md ("Small images") quotes its output.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--trajectories", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--upscale", type=int, default=1)
    a = ap.parse_args()

    from drnwm.data.gnm import GNMDataset
    from drnwm.masks import MaskConfig, build_triplet_masks
    from drnwm.masks.cache import triplets
    from drnwm.matching import SiftMatcher
    from drnwm.world import generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        generate_dataset(root, trajectories=a.trajectories, frames=a.frames, size=a.size, seed=a.seed,
                         test_fraction=0.0, progress=False)
        ds = GNMDataset(root, image_size=a.size)
        cfg = MaskConfig(image_size=(a.size, a.size), grid=(16, 16))
        matcher = SiftMatcher(upscale=a.upscale)
        n_matches, gated, positive = [], {"matches": 0, "poses": 0}, {"matches": 0, "poses": 0}
        n_trip = 0
        for traj in ds.trajectories():
            poses = ds.poses(traj)
            for p, g, f in triplets(ds.num_frames(traj), 3):
                ip, ig, i_f = ds.frame(traj, p), ds.frame(traj, g), ds.frame(traj, f)
                pf = matcher.match(ip, i_f)[:2]
                n_matches.append(len(pf[0]))
                for source in gated:
                    t = build_triplet_masks(ip, ig, i_f, source=source, matcher=matcher, camera=ds.camera,
                                            pose_p=poses[p], pose_g=poses[g], pose_f=poses[f], cfg=cfg, pf_matches=pf)
                    gated[source] += int(t.gated)
                    positive[source] += int(t.reliability > 0)
                n_trip += 1
    q = np.percentile(n_matches, [10, 50, 90])
    print(f"{a.trajectories} x {a.frames} frames at {a.size} px, SIFT upscale {a.upscale}, {n_trip} triplets")
    print(f"SIFT p-f matches: median {q[1]:.0f} (p10 {q[0]:.0f}, p90 {q[2]:.0f}), max {max(n_matches)}")
    for source, n in gated.items():
        print(f"{source}: r > 0 {100 * positive[source] / n_trip:.0f} %, not gated {100 * (n_trip - n) / n_trip:.0f} % "
              f"({n_trip - n} / {n_trip})")


if __name__ == "__main__":
    main()
