"""Drawing a triplet: matches, both epipolar lines and their intersection, and the token-grid mask."""

from __future__ import annotations

import numpy as np
import torch

from drnwm.geometry.epipolar import epipolar_lines
from drnwm.matching.base import to_uint8_image
from drnwm.utils.io import atomic_open


def _draw_line(ax, line, W, H, **kw):
    a, b, c = (float(v) for v in line)
    if abs(b) > abs(a):
        us = np.array([-0.5, W - 0.5])
        vs = -(a * us + c) / b
    elif abs(a) > 0:
        vs = np.array([-0.5, H - 0.5])
        us = -(b * vs + c) / a
    else:
        return
    ax.plot(us, vs, **kw)


def draw_triplet(img_p, img_g, img_f, triplet, out_path, max_lines: int = 12, title: str = "") -> None:
    """Save a PNG: past / future with the used correspondences, goal with the lines l_p (red),
    l_f (blue) and the intersections (yellow), and M_past (goal-token counts per valid pair)."""
    # lazy: matplotlib takes ~0.5 s to import, and its backend must be set before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imgs = [to_uint8_image(x) for x in (img_p, img_g, img_f)]
    H, W = imgs[0].shape[:2]
    res = triplet.result
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.4))
    for ax, im, name in zip(axes[:3], imgs, ("past p", "goal g", "future f")):
        ax.imshow(im)
        ax.set_title(name)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.axis("off")
    if triplet.pts_past is not None and len(triplet.pts_past):
        pp, pf = triplet.pts_past.numpy(), triplet.pts_fut.numpy()
        valid = res.valid.numpy() if res is not None else np.zeros(len(pp), bool)
        axes[0].scatter(pp[:, 0], pp[:, 1], s=6, c=np.where(valid, "lime", "grey"))
        axes[2].scatter(pf[:, 0], pf[:, 1], s=6, c=np.where(valid, "lime", "grey"))
        idx = np.flatnonzero(valid)[:max_lines]
        if len(idx) and triplet.F_past_goal is not None and triplet.F_fut_goal is not None:
            lp = epipolar_lines(triplet.F_past_goal, torch.as_tensor(pp[idx], dtype=torch.float64))
            lf = epipolar_lines(triplet.F_fut_goal, torch.as_tensor(pf[idx], dtype=torch.float64))
            for a, b in zip(lp, lf):
                _draw_line(axes[1], a, W, H, color="red", lw=0.8)
                _draw_line(axes[1], b, W, H, color="deepskyblue", lw=0.8)
            z = res.goal_points.numpy()[idx]
            axes[1].scatter(z[:, 0], z[:, 1], s=18, c="yellow", edgecolors="black", zorder=3)
    L = triplet.M_past.shape[0]
    gh = int(round(L ** 0.5))
    restricted = ~triplet.M_past.all(1)
    goal_use = triplet.M_past[restricted].sum(0).reshape(gh, L // gh).numpy() if restricted.any() \
        else np.zeros((gh, L // gh))
    axes[3].imshow(goal_use, cmap="viridis")
    axes[3].set_title(f"goal tokens enabled (M_past)\nr={triplet.reliability:.2f}"
                      f"{' GATED: full attention' if triplet.gated else ''}")
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_open(out_path, "wb") as f:
        fig.savefig(f, format="png", dpi=80)
    plt.close(fig)
