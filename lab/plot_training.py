"""Plot a run's training curve and its held-out conditioning probe from metrics.jsonl.

    python lab/plot_training.py runs/synthetic-base-cdit --out docs/figures/base-cdit-training.png

Left: the training loss (each logged step's batch mean, and a 20-point running mean). Right: the
held-out probe's x0-MSE at t in [500, 1000) with the true context, a swapped context and a swapped
action, and copy-last (the raw weights when logged, else the EMA, as `train.diag_every` wrote them;
an AC-DiT run: true / swapped / no anchor, the linear blend and copy-last). Also prints the probe rows.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def loss_label(run: Path) -> str:
    """The training loss's name from the run's config.json (its target and timestep weighting)."""
    try:
        diffusion = json.loads((run / "config.json").read_text()).get("diffusion", {})
    except (OSError, ValueError):
        diffusion = {}
    weighting = {"none": "uniform t", "min_snr": "Min-SNR weighted"}.get(diffusion.get("loss_weighting", "none"),
                                                                         diffusion.get("loss_weighting"))
    return f"{diffusion.get('prediction', 'x0')} loss ({weighting})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in (a.run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    loss = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    # the conditioning probe (cdit) or the anchor probe (acdit); raw weights when logged, else EMA
    kind = "anchor" if any("diag/x0_mse_anchor" in r for r in rows) else "true"
    pre = "diag_raw/" if any(f"diag_raw/x0_mse_{kind}" in r for r in rows) else "diag/"
    diag = [r for r in rows if f"{pre}x0_mse_{kind}" in r]
    curves = ((("anchor", "true anchor"), ("anchor_swap", "another sample's anchor"), ("no_anchor", "no anchor"),
               ("blend", "linear blend last frame -> anchor"), ("copy_last", "copy-last (no model)"))
              if kind == "anchor" else
              (("true", "true context + action"), ("ctx_swap", "another sample's context"),
               ("act_swap", "another sample's action"), ("copy_last", "copy-last (no model)")))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    s, v = np.array(loss).T
    ax1.plot(s, v, lw=0.6, alpha=0.4, label="logged batch loss")
    if len(v) >= 20:
        ax1.plot(s[19:], np.convolve(v, np.ones(20) / 20, mode="valid"), lw=1.5, label="running mean (20 logs)")
    ax1.set(xlabel="step", ylabel=loss_label(a.run), yscale="log", title="training loss")
    ax1.legend()
    ds = [r["step"] for r in diag]
    for key, label in curves:
        ax2.plot(ds, [r[f"{pre}x0_mse_{key}"] for r in diag], marker=".", label=label)
    probe = "anchor" if kind == "anchor" else "conditioning"
    weights = "raw weights" if pre == "diag_raw/" else "EMA"
    ax2.set(xlabel="step", ylabel="held-out x0-MSE, t in [500, 1000)", title=f"held-out {probe} probe ({weights})")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    for r in diag:
        print(r["step"], " ".join(f"{key} {r[pre + 'x0_mse_' + key]:.4f}" for key, _ in curves))

if __name__ == "__main__":
    main()
