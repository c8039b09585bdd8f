"""Plot a run's training curve and its held-out conditioning probe from metrics.jsonl.

    python scripts/plot_training.py runs/synthetic-base-cdit --out docs/figures/base-cdit-training.png

Left: the training loss (each logged step's batch mean, and a 20-point running mean). Right: the
held-out probe's x0-MSE at t in [500, 1000) with the true context, a swapped context and a swapped
action, and copy-last (EMA weights, as logged by `train.diag_every`). Also prints the probe rows.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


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
    diag = [r for r in rows if "diag/x0_mse_true" in r]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    s, v = np.array(loss).T
    ax1.plot(s, v, lw=0.6, alpha=0.4, label="logged batch loss")
    if len(v) >= 20:
        ax1.plot(s[19:], np.convolve(v, np.ones(20) / 20, mode="valid"), lw=1.5, label="running mean (20 logs)")
    ax1.set(xlabel="step", ylabel="x0 loss (uniform t)", yscale="log", title="training loss")
    ax1.legend()
    ds = [r["step"] for r in diag]
    for key, label in (("true", "true context + action"), ("ctx_swap", "another sample's context"),
                       ("act_swap", "another sample's action"), ("copy_last", "copy-last (no model)")):
        ax2.plot(ds, [r[f"diag/x0_mse_{key}"] for r in diag], marker=".", label=label)
    ax2.set(xlabel="step", ylabel="held-out x0-MSE, t in [500, 1000)", title="held-out probe (EMA)")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    for r in diag:
        print(r["step"], f"true {r['diag/x0_mse_true']:.4f} ctx-swap {r['diag/x0_mse_ctx_swap']:.4f} "
              f"({r['diag/ctx_gap']:.2f}x) act-swap {r['diag/x0_mse_act_swap']:.4f} ({r['diag/act_gap']:.2f}x)")


if __name__ == "__main__":
    main()
