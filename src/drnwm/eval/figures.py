"""Report figures from saved results (matplotlib, Agg backend): metrics against horizon, and
qualitative strips (ground truth, then each run's predictions, at every horizon).

Each function writes one PNG and returns whether there was anything to draw.
"""

from __future__ import annotations

import io
import math
import os
import textwrap
from pathlib import Path

import numpy as np

from drnwm.eval.results import METRICS, is_number
from drnwm.eval.tables import horizons_of, metric_cell
from drnwm.utils.io import atomic_write_bytes


def _finite_or_zero(x) -> float:
    return float(x) if x is not None and math.isfinite(x) else 0.0


def plot_metric(runs: list[dict], protocol: str, section: str, metric: str, path: str | os.PathLike) -> bool:
    """One metric against horizon, one line per run (error bars = sample std over seeds). False if no data."""
    # lazy: matplotlib takes ~0.5 s to import, and its backend must be set before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 3.2), dpi=110)
    any_line = False
    for r in runs:
        hs = [h for h in horizons_of([r], protocol, section) if is_number(metric_cell(r, protocol, section, h, metric))]
        if not hs:
            continue
        ms = [metric_cell(r, protocol, section, h, metric) for h in hs]
        ax.errorbar([float(h) for h in hs], [m["mean"] for m in ms], yerr=[_finite_or_zero(m.get("std")) for m in ms],
                    marker="o", capsize=3, label=r.get("name", ""))
        any_line = True
    if not any_line:
        plt.close(fig)
        return False
    label, lower = METRICS[metric]
    ax.set_xscale("log", base=2)
    ticks = sorted({float(h) for r in runs for h in horizons_of([r], protocol, section)})
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(f"{label} ({'lower' if lower else 'higher'} is better)")
    ax.set_title(f"{label} vs horizon ({protocol})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


def load_strips(run: dict) -> dict | None:
    """The run's strips.npz (saved by the runner): obs (C, H, W, 3), gt / pred (C, nh, H, W, 3) uint8."""
    p = run.get("_path")
    if not p:
        return None
    f = Path(p).parent / "strips.npz"
    if not f.is_file():
        return None
    with np.load(f, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def strip_label(name: str, width: int = 18) -> str:
    """A run's name wrapped into lines of at most `width` characters (words longer than that are
    broken): the strip's label column then stays one frame wide, where a long one-line name made
    tight_layout shrink every frame of the strip."""
    return textwrap.fill(name, width=width)


def plot_strip(runs: list[dict], strips: list[dict], case: int, path: str | os.PathLike) -> bool:
    """Qualitative strip for one case: rows = ground truth, then each run; columns = horizons."""
    # lazy: matplotlib takes ~0.5 s to import, and its backend must be set before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    usable = [(r, s) for r, s in zip(runs, strips) if s is not None and s["pred"].shape[0] > case]
    if not usable:
        return False
    ref = usable[0][1]
    hs = list(ref["horizons"])
    nrows, ncols = 1 + len(usable), 1 + len(hs)
    fig, axes = plt.subplots(nrows, ncols, figsize=(1.3 * ncols, 1.4 * nrows), dpi=110, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    axes[0, 0].imshow(ref["obs"][case])
    axes[0, 0].set_title("obs t=0", fontsize=7)
    for j, h in enumerate(hs):
        axes[0, j + 1].imshow(ref["gt"][case, j])
        axes[0, j + 1].set_title(f"{float(h):g}s", fontsize=7)
    axes[0, 1].text(0.03, 0.97, "GT", transform=axes[0, 1].transAxes, ha="left", va="top", fontsize=7,
                    bbox={"facecolor": "white", "alpha": 0.8, "pad": 1, "linewidth": 0})
    for i, (r, s) in enumerate(usable, start=1):
        axes[i, 0].text(0.5, 0.5, strip_label(r.get("name", "")), ha="center", va="center", fontsize=7)
        for j in range(min(len(hs), s["pred"].shape[1])):
            axes[i, j + 1].imshow(s["pred"][case, j])
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True
