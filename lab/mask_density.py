"""How much attention do the epipolar masks take away? The share of masked-out (source, goal) entries.

    python lab/mask_density.py --data data/arcs-64-rollout --checkpoint runs/export/s14-d60-masks \
        [--trajectories 16 --chunk-stride 8]

For every `--chunk-stride`-th chunk (p = c, goals c+1..c+3, f = c+4) of the first test trajectories,
the masks `drnwm.masks.chunk.chunk_masks` builds with the checkpoint's mask settings, from (a) its
matcher on the TRUE frames and (b) exact correspondences from the world's depth
(`drnwm.synthetic.geometry.ExactCorrespondences`; privileged, an upper bound). Prints the mean share
of False entries of M_past and M_fut (L x L, rows = source tokens), the share of goal tokens with at
least one source row that excludes them, and the gated share.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from drnwm.data.gnm import GNMDataset
from drnwm.masks import MaskConfig
from drnwm.masks.chunk import chunk_masks, matcher_for
from drnwm.models.checkpoint import config_value
from drnwm.rollout.model import checkpoint_mask_config
from drnwm.synthetic.geometry import ExactCorrespondences


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", required=True, help="a checkpoint folder whose config.json has a masks section")
    ap.add_argument("--trajectories", type=int, default=16)
    ap.add_argument("--chunk-stride", type=int, default=8)
    args = ap.parse_args()
    ds = GNMDataset(args.data)
    config = json.loads((Path(args.checkpoint) / "config.json").read_text())
    # the token grid inference builds the masks on
    grid = int(config_value(config, "input_size")) // int(config_value(config, "patch_size"))
    cfg = dataclasses.replace(checkpoint_mask_config(config.get("masks"), []) or MaskConfig(),
                              image_size=(ds.image_size, ds.image_size), grid=(grid, grid))
    exact, matcher = ExactCorrespondences(args.data, camera=ds.camera), matcher_for(cfg)
    rows: dict[str, list] = {f"{cfg.matcher} x{cfg.match_upscale:g} (true frames)": [], "exact (privileged)": []}
    for traj in ds.trajectories("test")[: args.trajectories]:
        poses = ds.poses(traj)
        for c in range(3, len(poses) - 4, args.chunk_stride):
            img = ds.frames(traj, [c, c + 4])
            for name in rows:
                pf = exact(poses[c], poses[c + 4]) if name.startswith("exact") else None
                cm = chunk_masks(img[0], img[1], ds.camera, poses[c], poses[c + 1:c + 4], poses[c + 4], cfg, matcher,
                                 pf_matches=pf)
                mp, mf = cm.mask_past.float(), cm.mask_future.float()
                rows[name].append((1 - mp.mean().item(), 1 - mf.mean().item(),
                                   (mp.min(1).values < 1).float().mean().item(), cm.num_gated / len(cm)))
    print(f"grid {grid} x {grid}, {cfg.variant} masks, n_min {cfg.n_min}, n_sat {cfg.n_sat}")
    for name, v in rows.items():
        a = np.asarray(v).mean(0)
        print(f"{name}: {len(v)} chunks; masked-out entries M_past {a[0]:.1%}, M_fut {a[1]:.1%}; "
              f"goal tokens restricted {a[2]:.1%}; gated {a[3]:.1%}")


if __name__ == "__main__":
    main()
